# hinge_offset3d_2d_uncertainty with the geometry-aware matrix diffusion in the loop (refinement:
# geometry_diffusion, one refinement round): Table 4's "+ geometry-aware diffusion" row with the axes that
# exist (no teacher yet).
defaults:
  - hinge_offset3d_2d_uncertainty
  - override refinement: geometry_diffusion
  - _self_

name: geometry_diffusion
loop:
  iterations: 1
loss_weights:
  # L_diff, summed over the refinement rounds
  diff: 1.0
