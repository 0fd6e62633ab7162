# Table 6's "depth + binary mask": DMM-Align with the teacher depth_binary.
defaults:
  - dmm_align
  - override teacher: depth_binary
  - _self_

name: dmm_teacher_depth_binary
