# @package _global_
# Table 4, "Partial DS + dustbin": the full model's formulation without the matrix diffusion (refinement
# none, loop.iterations 0). The same axes as t3_distillation_only (method.md lists both rows).
# dmm-align train ablation=t4_partial_ds_dustbin [data=...]
defaults:
  - override /model: dmm_align
  - override /model/refinement: none

model:
  name: t4_partial_ds_dustbin
  loop:
    # refinement rounds after round 0: none without a refinement stage
    iterations: 0
