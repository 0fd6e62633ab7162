# @package _global_
# Table 6, "Depth only + binary mask": the teacher conditioned on depth, a binary mask.
# dmm-align train ablation=t6_depth_binary [data=...]
defaults:
  - override /model: dmm_teacher_depth_binary

model:
  name: t6_depth_binary
