# Strict doubly stochastic: balanced log-space Sinkhorn inside each candidate patch pair, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.StrictDSMatching
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
extraction_threshold: 0.1
# per sample, keep only this many highest-weight correspondences (null: all)
max_correspondences: null
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
num_candidates: 4
# 2D3D-MATR's fine descriptor loss (term fine_desc, as in mutual_topk): a circle loss over 256 GT
# correspondences sampled across the whole pair, beside the formulation's per-patch-pair NLL (term fine)
descriptor_correspondences: 256
