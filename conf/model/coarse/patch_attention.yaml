# Coarse patch matching: patch tokens and point nodes, 3 x (self, cross) attention, mutual top-k pairs.
_target_: dmm_align.models.matching.coarse.CoarseMatching
img_dim: ${scale.feature_dim_c}
# KPConv-FPN's coarsest width: init_dim * 2^num_stages
pcd_dim: ${dmm_mul:16,${scale.pcd_init_dim}}
hidden_dim: ${scale.hidden_dim}
num_heads: ${scale.num_heads}
num_blocks: 3
num_frequencies: 6
patch_size: ${scale.patch_size}
patch_points: ${scale.patch_points}
min_patch_points: 5
topk: 3
threshold: 0.2
fallback_pairs: 96
max_train_pairs: 128
# GT patch pairs sampled for the fine stage need an overlap ratio above this
train_min_overlap: 0.0
# a fine pixel and a fine point correspond within these (the protocol's)
distance_3d: ${protocol.patch_3d_m}
distance_2d: ${protocol.patch_2d_px}
max_depth: ${protocol.max_depth_m}
