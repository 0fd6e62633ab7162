# The evaluation protocol of 2D3D-MATR (its eval.py, used by Diff2I2P and Diff-Reg): one node that the
# metrics, the patch and fine ground truth, the oracle, the pair construction and the pose solver share.
defaults:
  - /schema/protocol@_here_
  - _self_

name: matr
# IR: a correspondence is an inlier when its 3D residual is below this (metres)
inlier_m: 0.05
# FMR: a pair counts when its IR reaches this
fmr_ratio: 0.1
# RR: a pair is registered when the RMSE over its cloud is below this (metres)
rmse_m: 0.1
# a pixel and a point correspond (patch / fine GT, PIR, pair overlap) within 3.75 cm in 3D and 8 px
patch_3d_m: 0.0375
patch_2d_px: 8.0
# query depths beyond this are invalid (metres)
max_depth_m: 6.0
# PnP-RANSAC (P3P): inlier threshold (pixels) and iterations of the evaluated pose
ransac_px: 8.0
ransac_iterations: 50000
