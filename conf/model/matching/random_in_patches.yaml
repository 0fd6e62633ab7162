# Chance: the learned coarse stage, then a random point of the patch for every pixel of a candidate pair.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.RandomInPatchesMatching
seed: ${seed}
num_candidates: 4
