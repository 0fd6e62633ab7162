# @package _global_
# Table 6, "Depth + reprojection + soft mask": the teacher conditioned on depth and reprojection, a
# soft mask.
# dmm-align train ablation=t6_depth_reproj_soft [data=...]
defaults:
  - override /model: dmm_teacher_depth_reproj_soft

model:
  name: t6_depth_reproj_soft
