# @package _global_
# Table 5, "Without hinge": no differentiable hinge (a loop round's pose is PnP-RANSAC, no pose
# gradient into the matcher).
# dmm-align train ablation=t5_without_hinge [data=...]
defaults:
  - override /model: dmm_align
  - override /model/hinge: none

model:
  name: t5_without_hinge
