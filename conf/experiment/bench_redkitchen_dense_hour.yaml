# @package _global_
# bench_redkitchen_hour (3000 steps) at `scale=cpu_dense`, without validation: on the redkitchen sample the
# validation frames are the test frames, and a fixed budget reports its last checkpoint, so validating there
# would only cost time. Metrics against steps: add `callbacks=milestones` (benchmarks/rr_vs_steps.py).
defaults:
  - bench_redkitchen_hour
  - override /scale: cpu_dense
  - _self_

trainer:
  limit_val_batches: 0
  val_check_interval: 1000000
  check_val_every_n_epoch: null
