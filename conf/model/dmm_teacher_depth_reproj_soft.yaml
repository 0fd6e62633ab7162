# Table 6's "depth + reprojection + soft mask": DMM-Align with the teacher depth_reproj_soft.
defaults:
  - dmm_align
  - override teacher: depth_reproj_soft
  - _self_

name: dmm_teacher_depth_reproj_soft
