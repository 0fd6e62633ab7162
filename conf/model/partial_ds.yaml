# The matcher with the partial_ds fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: partial_ds
  - _self_

name: partial_ds
