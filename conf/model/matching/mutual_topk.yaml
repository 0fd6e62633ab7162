# 2D3D-MATR-style hard matching: mutual top-k on fine cosine similarity (k=1, cos >= 0.75 on 7-Scenes).
defaults:
  - /model/coarse@coarse: default
  - /model/extraction@_here_: default
  - _self_

_target_: dmm_align.models.matching.matchers.MutualTopKMatching
k: 1
# minimal cosine of a mutual match (2D3D-MATR: 0.75)
extraction_threshold: 0.75
# 2D3D-MATR's own fine loss: a circle loss over 256 GT correspondences sampled across the whole pair
# (term fine_desc), beside the per-patch-pair circle loss of the formulation (term fine)
descriptor_correspondences: 256
