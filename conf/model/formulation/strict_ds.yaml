# Strict doubly stochastic: balanced log-space Sinkhorn inside each candidate patch pair, no dustbin.
_target_: dmm_align.models.matching.formulations.StrictDS
iterations: 100
# backpropagate through the converged plan (one linear solve per patch pair) instead of the unrolled
# iterations: the same forward values, the same gradient to float rounding at 100 iterations, faster steps
# (benchmarks/results/step_profile.md)
gradient: implicit
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
