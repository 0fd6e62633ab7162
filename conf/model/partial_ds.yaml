# The matcher with the partial_ds fine formulation (paper Table 4), everything else as matr_baseline.
defaults:
  - matr_baseline
  - override matching: partial_ds
  - _self_

name: partial_ds
loss_weights:
  # Its NLL's unmatched-mass terms pull on the shared encoders 15-23x harder than the coarse loss at
  # initialization (benchmarks/results/loss_balance.md: 36.8 / 52.4 against 2.35 / 2.28 on synthetic /
  # redkitchen); at weight 1 its coarse stage lagged (redkitchen test PIR 7.6-7.9 % at 300 steps, the other
  # presets 21-24 %).
  # 0.05 brings the fine term to the coarse loss's scale.
  fine: 0.05
