# The matcher with the partial_ds_dustbin fine formulation: Partial doubly stochastic + dustbin (paper Table 4); everything else as matr_baseline.
defaults:
  - matr_baseline
  - override formulation@fine.formulation: partial_ds_dustbin
  - _self_

name: partial_ds_dustbin
fine:
  descriptor_correspondences: 0
extraction:
  threshold: 0.1
