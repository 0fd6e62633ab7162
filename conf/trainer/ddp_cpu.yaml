# Two CPU processes (Lightning DDP over gloo): multi-process training and evaluation without a GPU.
# Each process reads a disjoint share of the validation / test pairs (no padding) and the metrics
# concatenate per-pair values across processes, so they equal a one-process run's. Run it through the
# `dmm-align` command (Lightning starts the second process by re-running it); a sweep (-m) runs each row
# as its own process, into its own run folder.
defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  # stages that receive no input in a step (no patch pairs) leave their parameters without gradients
  find_unused_parameters: true
max_epochs: 20
log_every_n_steps: 10
# bitwise the same run for a seed: deterministic kernels (on the CPU no slower; index_put accumulation
# and its kin are otherwise not reproducible with more than one thread)
deterministic: true
