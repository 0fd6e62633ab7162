# @package _global_
# bench_synthetic_1000's budget on the real redkitchen sample, the same for every preset.
defaults:
  - bench_synthetic_1000
  - _self_
