# The geometry-conditioned teacher with G = D, the distillation where the cloud projects (a binary mask; Table 6);
# everything else as bundle_uncertainty.
defaults:
  - bundle_uncertainty
  - _self_

_target_: dmm_align.models.teacher.DepthBinaryTeacher
