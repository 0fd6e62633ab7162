# One process per GPU. Run sweeps as separate processes per row (not DDP inside a Hydra multirun).
defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: gpu
devices: -1
strategy: ddp
max_epochs: 20
log_every_n_steps: 50
