# The stage is absent: no local assignment (models without features, such as the oracle).
_target_: dmm_align.models.matching.fine.NoFine
