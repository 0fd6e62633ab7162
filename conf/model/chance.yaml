# Chance for the learned matchers: the same pipeline (trained coarse stage), random points inside
# each candidate patch pair. The coarse loss and the descriptor loss (fine_desc) train as in the other
# presets; the random fine stage's own loss is 0.
defaults:
  - matr_baseline
  - override matching: random_in_patches
  - _self_

name: chance
