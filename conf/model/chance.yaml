# Chance for the learned matchers: the same pipeline (trained coarse stage), random points inside
# each candidate patch pair. Only the coarse loss trains (the random fine stage's loss is 0).
defaults:
  - matr_baseline
  - override matching: random_in_patches
  - _self_

name: chance
