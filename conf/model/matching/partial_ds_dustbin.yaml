# Partial doubly stochastic + a learnable SuperGlue-style dustbin row and column.
defaults:
  - /model/coarse@coarse: default
  - /model/extraction@_here_: default
  - _self_

_target_: dmm_align.models.matching.matchers.PartialDSDustbinMatching
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
init_alpha: 1.0
extraction_threshold: 0.1
