# Partial doubly stochastic: row and column marginals <= 1, a learned total mass, no dustbin.
_target_: dmm_align.models.matching.formulations.PartialDS
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
# initial learned fraction of the pair's largest matching, min(pixels, points), that its plan transports
init_mass: 0.5
