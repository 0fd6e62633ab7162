# DMM-Align, the full model: partial DS + dustbin matching, the geometry-aware matrix diffusion in the loop,
# the full differentiable hinge, the geometry-conditioned teacher (bundle + uncertainty mask), full coupling.
# The ablation rows change one axis of it.
defaults:
  - geometry_diffusion
  - override teacher: bundle_uncertainty
  - override coupling: full
  - _self_

name: dmm_align
loss_weights:
  # the teacher's own denoising loss (trains only the teacher) and the distillation into the student
  teacher: 1.0
  distill: 0.1
