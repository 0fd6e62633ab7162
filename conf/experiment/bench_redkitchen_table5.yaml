# @package _global_
# The budget of the interim Table 5 rows (benchmarks/README.md, "Table 5"): each row fine-tunes a trained
# partial_ds_dustbin matcher (bench_redkitchen_hour, 3000 steps; `init_weights=<its last.ckpt>`, one per seed)
# for 1000 more steps with its hinge, and is tested on all 98 redkitchen test pairs. The row without a hinge
# fine-tunes the same way, so every row has had the same 4000 steps of matching losses. A hinge switches its
# pose loss on after model.hinge.pose_warmup_steps of the 1000. Extraction as bench_redkitchen_hour: each
# pair's 100 highest-scoring correspondences, in training too (what the hinge's DPnP solves from).
defaults:
  - bench_redkitchen_hour
  - _self_

trainer:
  max_steps: 1000
data:
  max_pairs:
    test: null
