# 2D3D-MATR-style hard matching: mutual top-k on fine cosine similarity (k=1, cos >= 0.75 on 7-Scenes).
defaults:
  - /model/coarse@coarse: default
  - _self_

_target_: dmm_align.models.matching.matchers.MutualTopKMatching
k: 1
threshold: 0.75
num_candidates: 4
# 2D3D-MATR's fine loss over GT correspondences sampled across the whole pair (term fine_desc)
descriptor_correspondences: 256
