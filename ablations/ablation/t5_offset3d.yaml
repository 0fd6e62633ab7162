# @package _global_
# Table 5, "+ 3D offset only": the hinge with a 3D residual offset only (no 2D offset, no uncertainty).
# dmm-align train ablation=t5_offset3d [data=...]
defaults:
  - override /model: dmm_align
  - override /model/hinge: offset3d

model:
  name: t5_offset3d
