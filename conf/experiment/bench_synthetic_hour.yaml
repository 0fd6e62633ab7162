# @package _global_
# bench_synthetic_1000_top100 with three times the steps (3000; matr_baseline on redkitchen: 26 minutes on
# 2 cores, training and evaluation) and validation every 1000 steps.
defaults:
  - bench_synthetic_1000_top100
  - _self_

trainer:
  max_steps: 3000
  val_check_interval: 1000
