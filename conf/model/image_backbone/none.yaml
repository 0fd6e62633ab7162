# The stage is absent: its input passes through unchanged.
_target_: dmm_align.models.identity.NoImageBackbone
