# @package _global_
# About an hour of this CPU for one run (3000 steps, 2 threads), with validation every 1000 steps:
# whether the fine stage learns with ten times bench_synthetic's steps.
defaults:
  - override /trainer: cpu

trainer:
  max_steps: 3000
  max_epochs: 100
  check_val_every_n_epoch: null
  val_check_interval: 1000
  log_every_n_steps: 20
model:
  optimizer:
    # the reference lr (1e-4) learns too slowly for this budget; 1e-3 collapses the coarse attention
    lr: 2.0e-4
  matching:
    # the pose solver gets each pair's most confident correspondences
    max_correspondences: 200
    coarse:
      max_train_pairs: 64
      # the fine stage trains on patch pairs that overlap (GeoTransformer's target generator: 0.1)
      train_min_overlap: 0.1
  val_ransac_iterations: 1000
data:
  max_pairs:
    val: 16
    test: 32
# the protocol's RANSAC iterations for the final test
test_ransac_iterations: 50000
