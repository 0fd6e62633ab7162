# @package _global_
# About an hour of this CPU for one run (3000 steps, 2 threads), with validation every 1000 steps:
# whether the fine stage starts to learn with ten times bench_synthetic's steps.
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
    coarse:
      max_train_pairs: 64
  val_ransac_iterations: 1000
data:
  max_pairs:
    val: 16
    test: 32
# the protocol's RANSAC iterations for the final test
test_ransac_iterations: 50000
