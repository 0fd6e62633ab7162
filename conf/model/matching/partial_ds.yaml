# Partial doubly stochastic: row and column marginals <= 1, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.PartialDSMatching
iterations: 100
extraction_threshold: 0.1
num_candidates: 4
