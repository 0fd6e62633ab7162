# Chance at the fine level: a random point of the patch for every pixel, drawn per image / cloud pair.
_target_: dmm_align.models.matching.formulations.RandomAssignment
seed: ${seed}
