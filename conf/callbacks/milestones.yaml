# The default callbacks and a checkpoint kept every 1000 steps (RUN_DIR/milestones/step-N.ckpt), for
# metrics against steps (benchmarks/rr_vs_steps.py): `dmm-align train ... callbacks=milestones`. The
# learning-rate schedules step per epoch, never by the budget, so a milestone at step N of a longer run is
# trained as a run of N steps.
defaults:
  - default
  - _self_

milestones:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/milestones
  save_top_k: -1
  every_n_train_steps: 1000
  # no "=" in the name: a path with one needs quotes in a Hydra override (ckpt_path='...')
  filename: step-{step}
  auto_insert_metric_name: false
