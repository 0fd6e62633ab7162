# The embedded benchmark: procedural rooms rendered on the CPU into the 7-Scenes layout on first use
# (into paths.cache_dir, keyed by a hash of the generator parameters).
defaults:
  - /schema/data@_here_
  - _self_

name: synthetic
reader:
  _target_: dmm_align.data.datasets.SyntheticRooms
  generator: {}
# 60 frames per room: shorter fragments and denser queries than 7-Scenes give enough pairs to train on
pairs:
  fragment_frames: 15
  query_stride: 2
