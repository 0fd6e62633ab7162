# @package _global_
# bench_redkitchen_closed_loop cut to 300 fine-tuning steps, so that the seven distinct rows of Tables 3 and 6
# fit two seeds into about two hours on two CPU cores (one run at a time at one thread each: ~8 min a run
# with its test on all 98 pairs). The hinge's pose loss switches on after 100 steps; the teacher's warm-up
# (model.teacher.warmup_steps, 150 of the 300) is an override of the rows that have a teacher, since the
# `none` teacher has no such key:
#   dmm-align sweep table3 rows=t3_diffusion_only experiment=bench_redkitchen_closed_loop_short ...
#   dmm-align sweep table3 rows=t3_distillation_only,t3_coexistence,full model.teacher.warmup_steps=150 ...
defaults:
  - bench_redkitchen_closed_loop
  - _self_

trainer:
  max_steps: 300
model:
  hinge:
    pose_warmup_steps: 100
