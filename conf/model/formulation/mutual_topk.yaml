# 2D3D-MATR-style hard matching: mutual top-k on fine cosine similarity (k=1, cos >= 0.75 on 7-Scenes).
_target_: dmm_align.models.matching.formulations.MutualTopK
k: 1
# minimal cosine of a mutual match: the extraction's minimal weight (the cosine), so one override of
# model.extraction.threshold changes both
threshold: ${model.extraction.threshold}
