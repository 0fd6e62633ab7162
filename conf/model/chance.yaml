# Chance for the learned matchers: the same pipeline (trained coarse stage), random points inside
# each candidate patch pair. Only the coarse loss trains (the random fine stage's loss is 0).
defaults:
  - matr_baseline
  - override formulation@fine.formulation: random
  - _self_

name: chance
fine:
  descriptor_correspondences: 0
extraction:
  # weights are uniform in (0, 1]: 0 keeps every row; a cap keeps a random subset
  threshold: 0.0
