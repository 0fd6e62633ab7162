_target_: dmm_align.models.image.resnet_fpn.ResNetFPN
in_channels: 1
channels: ${scale.img_channels}
coarse_dim: ${scale.feature_dim_c}
fine_dim: ${scale.feature_dim_f}
fine_stride: ${scale.fine_stride}
