# The matcher with the partial_ds fine formulation: Partial doubly stochastic (paper Table 4); everything else as matr_baseline.
defaults:
  - matr_baseline
  - override formulation@fine.formulation: partial_ds
  - _self_

name: partial_ds
fine:
  descriptor_correspondences: 0
extraction:
  threshold: 0.1
