# The extraction rule shared by every coarse-to-fine matching (merged into its config): each row's best
# entry becomes a weighted correspondence. A matching's own file sets its extraction_threshold.
# per sample, keep only this many most confident correspondences (null: all)
max_correspondences: null
# the cap ranks by fine score instead of weight (scores share one scale across patch pairs)
rank_by_score: false
# with a dustbin, drop rows whose dustbin mass exceeds their best entry
reject_dustbin_rows: true
# keep a row's best entry only when the row is also its column's best row
mutual_extraction: false
# each row's candidates exposed for refinement
num_candidates: 4
