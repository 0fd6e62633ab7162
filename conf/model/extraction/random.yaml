# Chance: random valid-depth pixels paired with random cloud points.
_target_: dmm_align.models.oracle.RandomExtraction
num_correspondences: 1000
max_depth: ${protocol.max_depth_m}
seed: ${seed}
