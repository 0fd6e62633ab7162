_target_: dmm_align.models.point.kpconv_fpn.KPConvFPN
init_dim: ${scale.pcd_init_dim}
fine_dim: ${scale.feature_dim_f}
num_stages: 4
voxel_size: ${scale.voxel_size}
kernel_size: 15
radius_factor: 2.5
sigma_factor: 2.0
neighbor_limits: ${scale.neighbor_limits}
# null: every KPConv aggregates with the fused CPU kernel (dmm_align/models/point/kpconv_aggregate.c, built
# with the system C compiler at first use) where it is built and the features are float32 on a CPU, else
# with PyTorch; true: always (an error where it cannot); false: the PyTorch path
fused_kpconv: null
