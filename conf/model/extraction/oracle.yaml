# Ground-truth correspondences from the batch (query depth + GT pose): the platform's self-check.
_target_: dmm_align.models.oracle.OracleExtraction
num_correspondences: 1000
pixel_noise: 0.0
outlier_fraction: 0.0
max_distance: ${protocol.patch_3d_m}
max_depth: ${protocol.max_depth_m}
seed: ${seed}
