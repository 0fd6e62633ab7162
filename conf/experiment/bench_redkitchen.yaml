# @package _global_
# The CPU budget of benchmarks/train_matchers.py on the real redkitchen sample: the same for every preset.
defaults:
  - override /trainer: cpu

trainer:
  max_steps: 300
  max_epochs: 100
  # no validation during training; the final weights are validated when training stops
  check_val_every_n_epoch: null
  val_check_interval: 1000000
  log_every_n_steps: 20
model:
  optimizer:
    # the reference lr (1e-4) learns too slowly for this budget; 1e-3 collapses the coarse attention
    lr: 2.0e-4
  coarse:
    max_train_pairs: 64
  val_ransac_iterations: 1000
data:
  max_pairs:
    val: 16
    test: 32
# the protocol's RANSAC iterations for the final test
test_ransac_iterations: ${protocol.ransac_iterations}
