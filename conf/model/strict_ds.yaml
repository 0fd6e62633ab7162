# The matcher with the strict_ds fine formulation: Strict doubly stochastic (paper Table 4); everything else as matr_baseline.
defaults:
  - matr_baseline
  - override formulation@fine.formulation: strict_ds
  - _self_

name: strict_ds
fine:
  descriptor_correspondences: 0
extraction:
  threshold: 0.1
