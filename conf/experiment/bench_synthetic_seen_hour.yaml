# @package _global_
# bench_synthetic_hour's budget on the synthetic benchmark split as 7-Scenes splits its scenes: the same four
# training rooms (the same training frames), validated and tested on other camera paths through the same part
# of each room (seq-02, seq-03 start where seq-01 starts) instead of on unseen rooms. On unseen rooms neither
# chance nor matr_baseline got above test IR 0.4 % or FMR 0 on this budget (bench_synthetic_hour).
defaults:
  - bench_synthetic_hour
  - _self_

data:
  reader:
    generator:
      shared_rooms: 4
      rooms_per_split: [0, 0, 0]
