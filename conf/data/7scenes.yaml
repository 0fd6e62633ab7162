# 7-Scenes (Glocker et al. 2013): set data.raw_root to the extracted dataset (<scene>/seq-XX/frame-*),
# or data.root to a folder written by `dmm-align prepare 7scenes`.
defaults:
  - /schema/data@_here_
  - _self_

name: 7scenes
reader:
  _target_: dmm_align.data.sevenscenes_official.SevenScenesDataset
  intrinsics: [[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]]
