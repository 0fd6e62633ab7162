# A few steps on the CPU: checks that a configuration runs end to end.
defaults:
  - /schema/trainer@_here_
  - _self_

accelerator: cpu
devices: 1
max_epochs: 1
max_steps: 4
limit_train_batches: 4
limit_val_batches: 2
limit_test_batches: 2
log_every_n_steps: 1
enable_progress_bar: false
enable_model_summary: false
# bitwise the same run for a seed: deterministic kernels (on the CPU no slower; index_put accumulation
# and its kin are otherwise not reproducible with more than one thread)
deterministic: true
