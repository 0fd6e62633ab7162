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
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
num_candidates: 4
