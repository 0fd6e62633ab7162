# 2D3D-MATR-style hard matching: mutual top-k on fine cosine similarity (k=1, cos >= 0.75 on 7-Scenes).
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.MutualTopKMatching
k: 1
# minimal cosine of a mutual match (2D3D-MATR: 0.75)
extraction_threshold: 0.75
# per sample, keep only this many highest-weight correspondences (null: all)
max_correspondences: null
# the cap ranks by fine score instead of weight (scores share one scale across patch pairs)
rank_by_score: false
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
num_candidates: 4
# 2D3D-MATR's own fine loss: a circle loss over 256 GT correspondences sampled across the whole pair
# (term fine_desc), beside the per-patch-pair circle loss of the formulation (term fine)
descriptor_correspondences: 256
