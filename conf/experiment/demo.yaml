# @package _global_
# `make demo` (`dmm-align demo`): the cpu-scale 2D3D-MATR-style baseline trained from scratch on the synthetic
# benchmark's four shared rooms (bench_synthetic_seen_hour's layout and recipe), tested with the protocol's
# PnP-RANSAC (50000 iterations) on the test camera paths through those rooms (seq-03, never trained on), and
# beside it the same checkpoint with chance fine matches on the same pairs. Every correspondence a pair keeps
# goes to RANSAC (no per-pair cap: `benchmarks/results/extraction_rule.md`). Sized to train and test in about
# ten minutes on 2 CPU cores (`benchmarks/results/demo.md`).
defaults:
  - bench_synthetic_seen_hour
  - override /model: matr_baseline
  - override /scale: cpu
  - _self_

task_name: demo
trainer:
  max_steps: 1500
  # no validation during training; the final weights are validated (on a few pairs) when training stops
  check_val_every_n_epoch: null
  val_check_interval: 1000000
model:
  extraction:
    max_correspondences: null
data:
  max_pairs:
    val: 8
    test: 32
