# The matcher with the partial_ds fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: partial_ds
  - _self_

name: partial_ds
# The partial plan's fine loss pulls the shared encoders away from the coarse task more than the other
# formulations do: on bench_redkitchen_hour seed 0 at step 1000, fine weight 1 gave val IR 3.1 %, FMR 6.2 %
# (train coarse loss 0.735), fine weight 0.25 gave val IR 18.8 %, FMR 71.9 % (train coarse loss 0.706).
loss_weights:
  fine: 0.25
