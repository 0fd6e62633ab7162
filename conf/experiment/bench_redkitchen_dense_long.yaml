# @package _global_
# bench_redkitchen_dense_hour with twice the steps (6000). The schedules step per epoch, so its step-3000
# milestone is trained as bench_redkitchen_dense_hour's last checkpoint.
defaults:
  - bench_redkitchen_dense_hour
  - _self_

trainer:
  max_steps: 6000
