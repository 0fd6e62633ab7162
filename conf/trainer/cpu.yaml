defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: cpu
devices: 1
max_epochs: 20
log_every_n_steps: 10
