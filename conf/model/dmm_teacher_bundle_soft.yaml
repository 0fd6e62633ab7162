# Table 6's "full bundle + soft mask": DMM-Align with the teacher bundle_soft.
defaults:
  - dmm_align
  - override teacher: bundle_soft
  - _self_

name: dmm_teacher_bundle_soft
