_target_: dmm_align.models.oracle.OracleMatching
num_correspondences: 1000
pixel_noise: 0.0
outlier_fraction: 0.0
max_distance: 0.0375
max_depth: 6.0
seed: ${seed}
