# One process per GPU (Lightning DDP over NCCL); trainer=ddp_cpu is the CPU counterpart (gloo).
# Each process reads a disjoint share of the validation / test pairs (no padding), so the metrics equal a
# one-process run's. Run it through the `dmm-align` command; a sweep (-m) runs each row as its own process,
# into its own run folder.
defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: gpu
devices: -1
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: nccl
  # stages that receive no input in a step (no patch pairs) leave their parameters without gradients
  find_unused_parameters: true
max_epochs: 20
log_every_n_steps: 50
