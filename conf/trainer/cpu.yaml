defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: cpu
devices: 1
max_epochs: 20
log_every_n_steps: 10
# bitwise the same run for a seed: deterministic kernels (on the CPU no slower; index_put accumulation
# and its kin are otherwise not reproducible with more than one thread)
deterministic: true
