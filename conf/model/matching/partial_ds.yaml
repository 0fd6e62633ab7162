# Partial doubly stochastic: row and column marginals <= 1, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - /model/extraction@_here_: default
  - _self_

_target_: dmm_align.models.matching.matchers.PartialDSMatching
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
extraction_threshold: 0.1
# initial learnable kernel offset: kernel = scores / temperature + offset - log(points of the patch), so a
# row of equal scores starts at mass exp(offset) < 1, inside its constraint
init_offset: -1.0
