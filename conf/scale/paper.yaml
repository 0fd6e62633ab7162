# The reference sizes (2D3D-MATR): full-resolution images, 30k points, wide channels. For a GPU.
defaults:
  - /schema/scale@_here_
  - _self_

name: paper
image_height: 480
image_width: 640
point_cap: 30000
img_channels: [128, 256, 512]
pcd_init_dim: 64
feature_dim_c: 256
feature_dim_f: 128
hidden_dim: 256
num_heads: 4
voxel_size: 0.025
fine_stride: 1
patch_size: 20
patch_points: 128
neighbor_limits: [38, 36, 36, 38]
