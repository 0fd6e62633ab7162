# The shared real sample: 600 frames of 7-Scenes redkitchen. Train = frames 0-399, val = test = 425-599.
defaults:
  - /schema/data@_here_
  - _self_

name: redkitchen
reader:
  _target_: dmm_align.data.datasets.RedKitchenSample
  intrinsics: [[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]]
  default_root: ../shared/data/7scenes-redkitchen
