# RGB-D Scenes V2 (Lai et al. 2014): set data.raw_root to the folder holding imgs/ and pc/,
# or data.root to a folder written by `dmm-align prepare rgbdv2`. No overlap filter (as 2D3D-MATR).
defaults:
  - /schema/data@_here_
  - _self_

name: rgbdv2
reader:
  _target_: dmm_align.data.rgbdv2.RGBDScenesV2Reader
  intrinsics: [[570.3, 0.0, 320.0], [0.0, 570.3, 240.0], [0.0, 0.0, 1.0]]
pairs:
  min_overlap: null
