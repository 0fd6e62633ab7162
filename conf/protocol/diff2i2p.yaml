# Diff2I2P's RGB-D thresholds (IR 2.5 cm, FMR 0.25, RMSE 3 cm); everything else as 2D3D-MATR's.
defaults:
  - matr
  - _self_

name: diff2i2p
inlier_m: 0.025
fmr_ratio: 0.25
rmse_m: 0.03
