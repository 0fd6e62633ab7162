# @package _global_
# bench_synthetic_1000_top100 with three times the steps (3000; matr_baseline on redkitchen: 26 minutes on
# 2 cores, training and evaluation) and validation every 1000 steps. The per-pair cap ranks by fine score:
# a transport plan normalises each patch pair on its own, so its weights do not rank entries of different
# pairs (on the 3000-step redkitchen strict_ds checkpoint the 100 highest-weight correspondences had IR 6.8 %,
# the 100 highest-score ones 22.0 %). Mutual top-k and chance rank the same either way.
defaults:
  - bench_synthetic_1000_top100
  - _self_

trainer:
  max_steps: 3000
  val_check_interval: 1000
model:
  extraction:
    rank_by_score: true
    # the extraction rule chosen on the synthetic validation paths (benchmarks/results/extraction_rule.md):
    # mutual matches only and up to 1000 per pair; RANSAC needs inliers spread over the image more than a
    # high inlier ratio, and 100 per pair halved RR
    mutual: true
    max_correspondences: 1000
data:
  max_pairs:
    # every test pair (redkitchen: 98): one pair is one RR point on 32, and the rows the tables compare differ
    # by a few
    test: null
