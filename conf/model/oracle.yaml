# Ground-truth correspondences (+ optional pixel noise and outliers) through the real evaluation path:
# the platform's self-check. Nothing to train.
defaults:
  - image_backbone: none
  - point_backbone: none
  - coarse: none
  - fine: none
  - extraction: oracle
  - refinement: none
  - hinge: none
  - geometry: zbuffer
  - teacher: none
  - pose_solver: ransac_p3p
  - _self_

_target_: dmm_align.models.module.RegistrationModule
name: oracle
loop:
  _target_: dmm_align.models.loop.LoopSettings
  iterations: 0
loss_weights: {}
optimizer: null
scheduler: null
val_ransac_iterations: 1000
