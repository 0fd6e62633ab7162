# Weights & Biases, offline: the run is written under <run dir>/wandb; upload later with `wandb sync`.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: dmm-align
  name: ${model.name}-${data.name}-s${seed}
  save_dir: ${paths.run_dir}
  offline: true
  log_model: false
