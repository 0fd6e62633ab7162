# @package _global_
# Table 4, "Strict doubly stochastic": strict DS fine matching, no matrix diffusion (refinement none,
# loop.iterations 0); hinge, teacher and coupling as the full model.
# dmm-align train ablation=t4_strict_ds [data=...]
defaults:
  - override /model: dmm_align
  - override /model/formulation@model.fine.formulation: strict_ds
  - override /model/refinement: none

model:
  name: t4_strict_ds
  loop:
    # refinement rounds after round 0: none without a refinement stage
    iterations: 0
