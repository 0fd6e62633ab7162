# Table 3's "coexistence without coupling": the diffusion and the teacher both on, but the refinement reads
# the initial pose's geometry in every round and the teacher a detached pose.
defaults:
  - dmm_align
  - override coupling: uncoupled
  - _self_

name: dmm_coexistence
