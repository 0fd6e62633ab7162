metrics:
  _target_: dmm_align.metrics.callback.RegistrationMetricsCallback
  # the protocol's thresholds (protocol=matr: 2D3D-MATR's IR 5 cm, FMR 0.1, RMSE 10 cm; protocol=diff2i2p)
  thresholds:
    inlier_m: ${protocol.inlier_m}
    fmr_ratio: ${protocol.fmr_ratio}
    rmse_m: ${protocol.rmse_m}
  max_depth: ${protocol.max_depth_m}
  # false: pixels without valid query depth count as IR outliers (as 2D3D-MATR's eval.py)
  mask_invalid_depth: false
  write_dir: ${paths.run_dir}
checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.run_dir}/checkpoints
  save_last: true
  save_top_k: 0
  # also mid-epoch, so a killed run loses at most this many steps
  every_n_train_steps: 100
# no NaN / Inf reaches the optimizer: a step whose loss or gradients are not finite is skipped (on every
# rank together), counted in train/skipped_steps; this many skipped steps in a row stop training
numerical_guard:
  _target_: dmm_align.numerics.NumericalGuard
  max_consecutive_skips: 10
  check_gradients: true
# the progress bar redraws this many times a second and takes a new value every this many batches (at
# Lightning's default, 100, its redraw thread held about 2 % of a CPU training run's profile samples, with the
# interpreter lock); left out when trainer.enable_progress_bar is false
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
  refresh_rate: 5
