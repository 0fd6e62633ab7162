# The stage is absent: the loop's rounds extract from the fine assignment unchanged.
_target_: dmm_align.models.identity.NoRefinement
