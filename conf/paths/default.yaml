defaults:
  - /schema/paths@_here_
  - _self_

root_dir: ${dmm_root:}
shared_dir: ${paths.root_dir}/../shared
data_dir: ${paths.root_dir}/data
# generated benchmarks and prepared pair indices
cache_dir: ${paths.root_dir}/.cache
output_dir: ${paths.root_dir}/outputs
# this run's folder (Hydra's run dir)
run_dir: ${hydra:runtime.output_dir}
