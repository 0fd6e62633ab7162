# Each pixel's best candidate becomes a weighted correspondence (read from the local assignment's top-k
# slice, which the loop's refinement edits). A preset sets its threshold.
_target_: dmm_align.models.matching.extraction.BestPerRow
# minimal weight (mutual top-k: minimal cosine)
threshold: 0.1
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual: false
# per sample, keep only this many most confident correspondences (null: all)
max_correspondences: null
# the cap ranks by fine score instead of weight (scores share one scale across patch pairs)
rank_by_score: false
