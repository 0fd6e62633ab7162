# @package _global_
# bench_synthetic_hour's budget (3000 steps, validation every 1000) on the real redkitchen sample.
defaults:
  - bench_synthetic_hour
  - _self_
