defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: gpu
devices: 1
max_epochs: 20
precision: 32-true
log_every_n_steps: 50
