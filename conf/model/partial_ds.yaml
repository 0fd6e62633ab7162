# The matcher with the partial_ds fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: partial_ds
  - _self_

name: partial_ds
# The partial plan's fine loss pulls the shared encoders off the coarse task more than the other
# formulations do. On bench_redkitchen_hour seed 0, fine weight 1 ended at train coarse loss 0.671 (mean of
# the last 250 steps), test IR 9.8 %, FMR 40.6 %, PIR 41.6 %; weight 0.25 at 0.611, 17.5 %, 71.9 %, 58.1 %.
# Seed 1 with weight 0.25 ended at 0.669, test IR 3.9 %, FMR 15.6 %, PIR 28.2 % (benchmarks/README.md).
loss_weights:
  fine: 0.25
