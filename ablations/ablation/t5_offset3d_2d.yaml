# @package _global_
# Table 5, "+ 3D offset + 2D offset": the hinge with 3D and 2D offsets, no uncertainty weighting.
# dmm-align train ablation=t5_offset3d_2d [data=...]
defaults:
  - override /model: dmm_align
  - override /model/hinge: offset3d_2d

model:
  name: t5_offset3d_2d
