# @package _global_
# `make demo`: trains the cpu-scale 2D3D-MATR-style baseline on the synthetic benchmark, then tests it on
# the test split with the protocol's RANSAC (50000 iterations) and prints IR / FMR / RR / PIR.
defaults:
  - override /data: synthetic
  - override /model: matr_baseline
  - override /scale: cpu
  - override /trainer: cpu

task_name: demo
trainer:
  max_steps: 300
  max_epochs: 100
  # no validation during training; the final weights are validated when training stops
  check_val_every_n_epoch: null
  val_check_interval: 1000000
  log_every_n_steps: 20
model:
  optimizer:
    # as the benchmark budgets: the reference lr (1e-4) is slow at this budget, 1e-3 collapses the attention
    lr: 2.0e-4
  coarse:
    max_train_pairs: 64
  val_ransac_iterations: 1000
data:
  max_pairs:
    val: 16
