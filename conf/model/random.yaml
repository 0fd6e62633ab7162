# Chance: random pixels paired with random points through the real evaluation path.
defaults:
  - oracle
  - override matching: random
  - _self_

name: random
