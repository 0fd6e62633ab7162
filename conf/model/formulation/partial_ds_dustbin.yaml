# Partial doubly stochastic + a learnable SuperGlue-style dustbin row and column.
_target_: dmm_align.models.matching.formulations.PartialDSDustbin
iterations: 100
# backpropagate through the converged plan (one linear solve per patch pair) instead of the unrolled
# iterations: the same forward values, the same gradient to float rounding at 100 iterations, faster steps
# (benchmarks/results/step_profile.md)
gradient: implicit
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
init_alpha: 1.0
