# @package _global_
# The budget of the interim Table 5 rows (benchmarks/README.md, "Table 5"): bench_redkitchen_1000 (1000 steps,
# each pair's 200 most confident correspondences) tested on all 98 redkitchen test pairs, the same for every
# hinge. The differentiable hinges switch their pose loss on after model.hinge.pose_warmup_steps.
defaults:
  - bench_redkitchen_1000
  - _self_

data:
  max_pairs:
    test: null
