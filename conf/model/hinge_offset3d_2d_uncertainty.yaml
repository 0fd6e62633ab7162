# partial_ds_dustbin with the full differentiable hinge: 3D and 2D residual offsets and a per-match uncertainty
# (hinge: offset3d_2d_uncertainty); a Table 5 row with the axes that exist (no matrix diffusion, no teacher yet).
# Its DPnP pose is reported beside RANSAC's.
defaults:
  - partial_ds_dustbin
  - override hinge: offset3d_2d_uncertainty
  - _self_

name: hinge_offset3d_2d_uncertainty
loss_weights:
  # L_pose (after model.hinge.pose_warmup_steps) and L_off
  pose: 1.0
  offset: 0.1
  # the uncertainty's NLL
  sigma: 0.1
