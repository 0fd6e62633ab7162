# dmm-align train: fit a model, then test it with the protocol settings.
# Order matters: later entries override earlier ones; `experiment` and `ablation` come last.
defaults:
  # _self_ first: the groups below, and last `experiment` / `ablation`, override this file's keys
  - _self_
  - paths: default
  - protocol: matr
  - scale: cpu
  - data: synthetic
  - model: oracle
  - trainer: cpu
  - logger: wandb_offline
  - callbacks: default
  - experiment: null
  - ablation: null
  - override hydra/help: dmm

task_name: train
seed: 0
# a checkpoint to resume from; when null and <run dir>/checkpoints/last.ckpt exists, training resumes from it
ckpt_path: null
# a trained checkpoint whose weights start this run (fine-tuning: a fresh optimizer and step counter); stages
# whose class differs from the checkpoint's keep their initialization. A resumed run ignores it.
init_weights: null
test_after_fit: true
# keep the memory a step frees in the process for the next step instead of giving it back to the system
# (glibc malloc, dmm_align/host_memory.py; nothing elsewhere): fewer page faults a step, resident memory
# near the run's peak
retain_freed_memory: true
# RANSAC iterations of the final test (the protocol's 50000)
test_ransac_iterations: ${protocol.ransac_iterations}

hydra:
  run:
    dir: ${paths.output_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_dir}/${task_name}-multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    name: train
    chdir: false
