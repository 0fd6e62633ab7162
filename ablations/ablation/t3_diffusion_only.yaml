# @package _global_
# Table 3, "Matrix diffusion only": the full model without the teacher.
# dmm-align train ablation=t3_diffusion_only [data=...]
defaults:
  - override /model: dmm_diffusion_only

model:
  name: t3_diffusion_only
