# @package _global_
# bench_redkitchen_hour with twice the steps (6000), for one row: what a longer budget changes.
defaults:
  - bench_redkitchen_hour
  - _self_

trainer:
  max_steps: 6000
