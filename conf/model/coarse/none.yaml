# The stage is absent: no patch pairs (models without features, such as the oracle).
_target_: dmm_align.models.matching.coarse.NoCoarse
