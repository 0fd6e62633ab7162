# Partial doubly stochastic + a learnable SuperGlue-style dustbin row and column.
_target_: dmm_align.models.matching.formulations.PartialDSDustbin
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
init_alpha: 1.0
