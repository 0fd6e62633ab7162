# Strict doubly stochastic: balanced log-space Sinkhorn inside each candidate patch pair, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - /model/extraction@_here_: default
  - _self_

_target_: dmm_align.models.matching.matchers.StrictDSMatching
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
extraction_threshold: 0.1
