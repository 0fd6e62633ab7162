# partial_ds_dustbin with the geometry-aware matrix diffusion in the loop and nothing else changed (no hinge:
# each round's pose is PnP-RANSAC's, without gradient): the interim "+ geometry-aware diffusion" row of
# Table 4, one axis away from the interim partial_ds_dustbin row. The full model's diffusion row reads the
# hinge's pose instead (geometry_diffusion).
defaults:
  - partial_ds_dustbin
  - override refinement: geometry_diffusion
  - _self_

name: partial_ds_dustbin_diffusion
loop:
  iterations: 1
loss_weights:
  # L_diff, summed over the refinement rounds
  diff: 1.0
