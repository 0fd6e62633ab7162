# @package _global_
# `make demo`: the oracle through the full evaluation path on the synthetic benchmark.
defaults:
  - override /data: synthetic
  - override /model: oracle

task_name: demo
