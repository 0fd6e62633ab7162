# The stage is absent: no teacher losses, and no geometric state is rendered for it.
_target_: dmm_align.models.identity.NoTeacher
