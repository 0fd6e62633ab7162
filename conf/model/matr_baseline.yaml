# The 2D3D-MATR-style baseline: ResNet-FPN + KPConv-FPN, coarse patch matching, mutual top-k fine matching.
defaults:
  - image_backbone: resnet_fpn
  - point_backbone: kpconv_fpn
  - matching: mutual_topk
  - refinement: none
  - hinge: none
  - distillation: none
  - pose_solver: ransac_p3p
  - _self_

_target_: dmm_align.models.module.RegistrationModule
name: matr_baseline
loss_weights:
  coarse: 1.0
  fine: 1.0
  fine_desc: 1.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4
  weight_decay: 1.0e-6
scheduler:
  _target_: torch.optim.lr_scheduler.StepLR
  _partial_: true
  step_size: 1
  gamma: 0.95
# validation uses fewer RANSAC iterations than the final test (test_ransac_iterations)
val_ransac_iterations: 5000
