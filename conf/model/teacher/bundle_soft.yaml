# The geometry-conditioned teacher with G = (D, V, R, C), the distillation masked by the soft visibility V (Table 6);
# everything else as bundle_uncertainty.
defaults:
  - bundle_uncertainty
  - _self_

_target_: dmm_align.models.teacher.BundleSoftTeacher
