# Strict doubly stochastic: balanced log-space Sinkhorn inside each candidate patch pair, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.StrictDSMatching
iterations: 100
extraction_threshold: 0.1
num_candidates: 4
