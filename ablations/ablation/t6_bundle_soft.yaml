# @package _global_
# Table 6, "Full geometry bundle + soft mask": the teacher on the full bundle, a soft mask without the
# matching's certainty.
# dmm-align train ablation=t6_bundle_soft [data=...]
defaults:
  - override /model: dmm_teacher_bundle_soft

model:
  name: t6_bundle_soft
