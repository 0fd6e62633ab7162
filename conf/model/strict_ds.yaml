# The matcher with the strict_ds fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: strict_ds
  - _self_

name: strict_ds
