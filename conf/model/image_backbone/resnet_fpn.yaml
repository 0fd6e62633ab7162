_target_: dmm_align.models.image.resnet_fpn.ResNetFPN
in_channels: 1
channels: ${scale.img_channels}
coarse_dim: ${scale.feature_dim_c}
fine_dim: ${scale.feature_dim_f}
fine_stride: ${scale.fine_stride}
# float32, bfloat16 (autocast, float32 features out) or auto: bfloat16 on a CPU with native bfloat16
# arithmetic (AVX512-BF16 / AMX), float32 on GPUs and other CPUs
precision: auto
