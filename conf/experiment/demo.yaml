# @package _global_
# `make demo` (`dmm-align demo`): the cpu-scale matcher with the strict doubly stochastic fine formulation
# (Table 4's first row), trained from scratch on the synthetic benchmark's four shared rooms
# (bench_synthetic_seen_hour's layout and recipe), tested with the protocol's
# PnP-RANSAC (50000 iterations) on the test camera paths through those rooms (seq-03, never trained on), and
# beside it the same checkpoint with chance fine matches on the same pairs. Extraction keeps mutual matches
# only (a transport plan spreads one point over several pixels) and each pair's 300 highest-scoring ones,
# for both rows: uncapped, chance's thousands of random matches per pair make its 50000 RANSAC iterations take
# tens of seconds per pair (`benchmarks/results/extraction_rule.md`: RR against the cap and the mutual check).
# The 2D3D-MATR-style baseline (`model=matr_baseline`) learns its fine matches several times slower here.
# Sized to train and test in about ten minutes on 2 CPU cores (`benchmarks/results/demo.md`); at 900 steps RR
# varied from run to run between a few and 30 % on these 32 pairs, so the budget keeps its 1000 steps.
defaults:
  - bench_synthetic_seen_hour
  - override /model: strict_ds
  - override /scale: cpu
  - _self_

task_name: demo
trainer:
  max_steps: 1000
  # no validation: the demo tests its final weights beside chance
  check_val_every_n_epoch: null
  val_check_interval: 1000000
  limit_val_batches: 0
model:
  extraction:
    mutual: true
    max_correspondences: 300
data:
  max_pairs:
    val: 8
    test: 32
