# Fine matching inside each candidate patch pair; the formulation (group model/formulation) turns its scores
# into the soft local assignment. A preset picks it in its defaults (`formulation@fine.formulation: NAME`).
_target_: dmm_align.models.matching.fine.LocalMatching
# each pixel's candidate points exposed for the loop's refinement and the extraction
num_candidates: 4
# fine ground truth: a pixel and a point correspond within these (the protocol's)
distance_3d: ${protocol.patch_3d_m}
distance_2d: ${protocol.patch_2d_px}
# the fine GT keeps only mutual nearest neighbours
gt_mutual: false
# > 0: 2D3D-MATR's fine loss over this many GT correspondences sampled across the whole pair (term fine_desc)
descriptor_correspondences: 0
descriptor_negative_3d: 0.1
descriptor_negative_2d: 12.0
