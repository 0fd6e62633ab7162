_target_: dmm_align.models.image.resnet_fpn.ResNetFPN
in_channels: 1
channels: ${scale.img_channels}
coarse_dim: ${scale.feature_dim_c}
fine_dim: ${scale.feature_dim_f}
fine_stride: ${scale.fine_stride}
# the encoder's arithmetic: float32, bfloat16 (autocast, float32 features out) or auto (bfloat16 on a CPU
# with native bfloat16 arithmetic, AVX512-BF16 / AMX; float32 on GPUs and other CPUs). Training takes
# train_precision, evaluation and inference precision: bfloat16 features move a fixed checkpoint's
# correspondences enough to flip near-threshold registrations (benchmarks/results/speedup_equality.md)
precision: float32
train_precision: auto
