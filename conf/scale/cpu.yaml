# Sizes for 2 CPU cores: trains in minutes. Same stages as `paper`, smaller widths and inputs.
defaults:
  - /schema/scale@_here_
  - _self_

name: cpu
image_height: 240
image_width: 320
point_cap: 8000
img_channels: [32, 64, 128]
pcd_init_dim: 16
feature_dim_c: 64
feature_dim_f: 64
hidden_dim: 64
num_heads: 4
voxel_size: 0.05
fine_stride: 2
patch_size: 16
patch_points: 64
neighbor_limits: [24, 24, 24, 24]
