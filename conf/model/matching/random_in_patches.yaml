# Chance: the learned coarse stage, then a random point of the patch for every pixel of a candidate pair.
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.RandomInPatchesMatching
seed: ${seed}
# weights are uniform in (0, 1]: 0 keeps every row
extraction_threshold: 0.0
# per sample, keep only this many correspondences, a random subset (null: all)
max_correspondences: null
# the cap ranks by fine score instead of weight (scores share one scale across patch pairs)
rank_by_score: false
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
num_candidates: 4
