# Table 3's "distillation only": DMM-Align without the matrix diffusion (no refinement round; the teacher
# reads round 0's pose).
defaults:
  - dmm_align
  - override refinement: none
  - _self_

name: dmm_distillation_only
loop:
  iterations: 0
