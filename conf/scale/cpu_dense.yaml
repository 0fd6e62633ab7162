# `cpu` at the paper's 2.5 cm level-0 voxel with each fragment whole: a 7-Scenes fragment holds about 24000
# points at 2.5 cm, so the cap keeps every one. A pixel's fine match is then a point of the dense cloud, not
# of an 8000-point sample at 5 cm, which is what limits the pose's precision at `cpu`; a step costs about twice
# as much (benchmarks/notes/2026-12-25-partial-transport-and-what-a-step-costs.md).
defaults:
  - cpu
  - _self_

name: cpu_dense
point_cap: 30000
voxel_size: 0.025
