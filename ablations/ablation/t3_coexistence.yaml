# @package _global_
# Table 3, "Coexistence without coupling": diffusion and teacher both on, uncoupled (the refinement
# reads the initial pose's geometry, the teacher a detached pose).
# dmm-align train ablation=t3_coexistence [data=...]
defaults:
  - override /model: dmm_coexistence

model:
  name: t3_coexistence
