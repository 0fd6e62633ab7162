# @package _global_
# bench_synthetic_1000_top100's budget on the real redkitchen sample.
defaults:
  - bench_synthetic_1000_top100
  - _self_
