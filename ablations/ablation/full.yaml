# @package _global_
# Tables 3-6, last row: DMM-Align (full), the model every other row changes one axis of.
# dmm-align train ablation=full [data=...]
defaults:
  - override /model: dmm_align

model:
  name: full
