# Strict doubly stochastic: balanced log-space Sinkhorn inside each candidate patch pair, no dustbin.
_target_: dmm_align.models.matching.formulations.StrictDS
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
