# dmm-align eval: evaluate a preset (model=...) or a checkpoint (ckpt_path=...) on a split.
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

task_name: eval
seed: 0
# keep the memory a step frees in the process for the next step instead of giving it back to the system
# (glibc malloc, dmm_align/host_memory.py; nothing elsewhere): fewer page faults a step, resident memory
# near the run's peak
retain_freed_memory: true
# a trained checkpoint: the model is rebuilt from the config stored inside it
ckpt_path: null
split: test
# replace the fine stage by a random point of the patch per pixel: chance on this model's coarse stage
fine_chance: false
# with ckpt_path: keys of the checkpoint's stored model config to change for this evaluation, e.g.
# +model_override.loop.iterations=0 (the refinement off) or +model_override.refinement.start_step=100
model_override: {}
test_ransac_iterations: ${protocol.ransac_iterations}

hydra:
  run:
    dir: ${paths.output_dir}/${task_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: ${paths.output_dir}/${task_name}-multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    name: eval
    chdir: false
