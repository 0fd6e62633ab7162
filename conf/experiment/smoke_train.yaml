# @package _global_
# A short CPU training run on the synthetic benchmark, for trying a preset end to end.
defaults:
  - override /trainer: cpu

trainer:
  max_steps: 200
  max_epochs: 100
  # no validation during training; the final weights are validated when training stops
  check_val_every_n_epoch: null
  val_check_interval: 1000000
data:
  max_pairs:
    val: 10
    test: 30
test_ransac_iterations: 5000
