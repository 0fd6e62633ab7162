# partial_ds_dustbin with the differentiable hinge of 3D and 2D residual offsets (hinge: offset3d_2d); a Table 5 row
# with the axes that exist (no matrix diffusion, no teacher yet). Its DPnP pose is reported beside RANSAC's.
defaults:
  - partial_ds_dustbin
  - override hinge: offset3d_2d
  - _self_

name: hinge_offset3d_2d
loss_weights:
  # L_pose (after model.hinge.pose_warmup_steps) and L_off
  pose: 1.0
  offset: 0.1
