app_name: dmm-align
header: |
  dmm-align ${hydra.job.name}: Hydra overrides select config options (group=option) and set keys (key=value).

    dmm-align train data=redkitchen model=matr_baseline scale=cpu
    dmm-align eval model=oracle data=synthetic logger=none
    dmm-align eval ckpt_path=outputs/train/<run>/checkpoints/last.ckpt data=redkitchen
    dmm-align train -m model=matr_baseline,strict_ds seed=0,1     (multirun: one run per combination)
    dmm-align train hydra.run.dir=outputs/my_run                  (a fixed run folder; rerunning resumes)

  Each run writes into its run folder: config.yaml, metrics.json, metrics.md, checkpoints/last.ckpt,
  and the offline wandb run (upload with `wandb sync <run folder>/wandb/offline-run-*`).
  `--cfg job` prints the composed config; `--info defaults` shows where each part comes from.
footer: |
  Misspelled keys are rejected; add a new key with +key=value. Docs: README.md.
template: |
  ${hydra.help.header}
  == Config groups ==
  $APP_CONFIG_GROUPS
  == Config ==
  $CONFIG
  ${hydra.help.footer}
