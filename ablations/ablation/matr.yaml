# @package _global_
# Tables 1-2, the 2D3D-MATR-style row: the baseline matcher (mutual top-k, open loop, no hinge, no
# teacher), trained and evaluated by this platform.
# dmm-align train ablation=matr [data=...]
defaults:
  - override /model: matr_baseline

model:
  name: matr
