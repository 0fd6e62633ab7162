# dmm-align sweep-job: one job of a sweep's plan (<sweep dir>/plan.json, written by `dmm-align sweep`), which
# starts that job's `dmm-align train` process. `dmm-align sweep` runs the jobs as one Hydra multirun, so the
# Hydra launcher (hydra/launcher=basic|joblib|submitit_local|submitit_slurm) decides where and how many at once:
#   dmm-align sweep-job -m job=0,1,3 plan=<sweep dir>/plan.json hydra/launcher=joblib hydra.launcher.n_jobs=2 \
#       hydra.sweep.dir=<sweep dir>/.hydra_jobs/<plan id>
# the plan file (absolute path)
plan: ???
# the index of the job in the plan's jobs
job: ???

hydra:
  run:
    dir: outputs/sweep-job/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    # set by `dmm-align sweep`: a hidden folder of the sweep folder (`dmm-align tables` skips it)
    dir: outputs/sweep-job-multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    name: sweep_job
    chdir: false
