# @package _global_
# Table 3, "Distillation only": the full model without the matrix diffusion (refinement none,
# no refinement round; the teacher reads round 0's pose).
# dmm-align train ablation=t3_distillation_only [data=...]
defaults:
  - override /model: dmm_distillation_only

model:
  name: t3_distillation_only
