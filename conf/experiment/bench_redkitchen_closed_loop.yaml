# @package _global_
# The budget of the interim Table 3 and Table 6 rows (the teacher and the coupling variants): each row
# fine-tunes a trained partial_ds_dustbin_diffusion matcher (bench_redkitchen_hour, 3000 steps;
# `init_weights=<its last.ckpt>`, seed s from the matcher of seed s) for 1000 more steps with its hinge,
# teacher and coupling, and is tested on all 98 redkitchen test pairs. A row without the diffusion keeps the
# matcher's other weights; the hinge and the teacher start from their initialization (their pose and
# distillation terms switch on after their warm-ups: model.hinge.pose_warmup_steps,
# model.teacher.warmup_steps).
defaults:
  - bench_redkitchen_hour
  - _self_

trainer:
  max_steps: 1000
data:
  max_pairs:
    test: null
