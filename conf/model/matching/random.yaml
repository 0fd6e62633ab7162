_target_: dmm_align.models.oracle.RandomMatching
num_correspondences: 1000
max_depth: 6.0
seed: ${seed}
