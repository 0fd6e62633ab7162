# Table 3's "matrix diffusion only": DMM-Align without the teacher.
defaults:
  - dmm_align
  - override teacher: none
  - _self_

name: dmm_diffusion_only
