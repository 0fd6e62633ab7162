# @package _global_
# bench_synthetic_1000 with one extraction for every preset: no weight threshold, each pair's 100 most
# confident correspondences (chance: a random 100). At 1000 steps the Sinkhorn weights rarely reach the
# presets' 0.1 and the fine cosines 2D3D-MATR's 0.75, which left pairs with no correspondence; ranking by
# weight keeps what the fine stage is surest of (benchmarks/results/extraction_sweep.md), and 32 validation
# pairs make a validation IR of about 1 % distinguishable from chance.
defaults:
  - bench_synthetic_1000
  - _self_

model:
  extraction:
    threshold: 0.0
    max_correspondences: 100
data:
  max_pairs:
    val: 32
