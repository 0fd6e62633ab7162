# Partial doubly stochastic: row and column marginals <= 1, no dustbin.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.PartialDSMatching
iterations: 100
# fixed divisor of the fine scores before Sinkhorn (< 1 sharpens)
temperature: 1.0
extraction_threshold: 0.1
# per sample, keep only this many highest-weight correspondences (null: all)
max_correspondences: null
# the cap ranks by fine score instead of weight (scores share one scale across patch pairs)
rank_by_score: false
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
num_candidates: 4
