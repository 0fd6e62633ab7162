# The matcher with the partial_ds_dustbin fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: partial_ds_dustbin
  - _self_

name: partial_ds_dustbin
