# Chance: the learned coarse stage, then a random point of the patch for every pixel of a candidate pair.
defaults:
  - /model/coarse@coarse: default
  - /model/extraction@_here_: default
  - _self_

_target_: dmm_align.models.matching.matchers.RandomInPatchesMatching
seed: ${seed}
# weights are uniform in (0, 1]: 0 keeps every row
extraction_threshold: 0.0
# a cap keeps a random subset: chance's weights and scores are its random confidences
