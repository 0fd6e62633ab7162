# Chance: random pixels paired with random points through the real evaluation path.
defaults:
  - oracle
  - override extraction: random
  - _self_

name: random
