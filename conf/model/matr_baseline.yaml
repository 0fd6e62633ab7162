# The 2D3D-MATR-style baseline: ResNet-FPN + KPConv-FPN, coarse patch matching, mutual top-k fine matching,
# open loop (no refinement rounds), no hinge, no teacher. The other presets change one axis of it.
defaults:
  - image_backbone: resnet_fpn
  - point_backbone: kpconv_fpn
  - coarse: patch_attention
  - fine: local
  - formulation@fine.formulation: mutual_topk
  - extraction: best_per_row
  - refinement: none
  - hinge: none
  - geometry: zbuffer
  - teacher: none
  - coupling: full
  - pose_solver: ransac_p3p
  - _self_

_target_: dmm_align.models.module.RegistrationModule
name: matr_baseline
loop:
  _target_: dmm_align.models.loop.LoopSettings
  # refinement rounds after round 0 (0: open loop, the refinement never runs)
  iterations: 0
fine:
  # 2D3D-MATR's own fine loss: a circle loss over 256 GT correspondences sampled across the whole pair
  # (term fine_desc), beside the per-patch-pair circle loss of the formulation (term fine)
  descriptor_correspondences: 256
extraction:
  # minimal cosine of a mutual match (2D3D-MATR: 0.75)
  threshold: 0.75
loss_weights:
  coarse: 1.0
  fine: 1.0
  fine_desc: 1.0
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 1.0e-4
  weight_decay: 1.0e-6
  # one fused kernel for every parameter (3 ms a step on 2 CPU cores, 10 ms for the per-tensor loop); the
  # same update to float rounding
  fused: true
scheduler:
  _target_: torch.optim.lr_scheduler.StepLR
  _partial_: true
  step_size: 1
  gamma: 0.95
# validation uses fewer RANSAC iterations than the final test (test_ransac_iterations)
val_ransac_iterations: 5000
