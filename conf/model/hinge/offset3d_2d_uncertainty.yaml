# The full hinge (Table 5's last row): 3D and 2D offsets and a per-match uncertainty; DPnP weighs each match
# w / sigma^2, and sigma is trained by the Gaussian NLL of the match's residual under the GT pose (term sigma).
defaults:
  - offset3d_2d
  - _self_

_target_: dmm_align.models.hinge.UncertainOffsetHinge
# sigma of an untrained head, and its bounds (pixels); residuals above residual_cap count as residual_cap
sigma_0: ${protocol.ransac_px}
sigma_min: 0.5
sigma_max: 1000.0
residual_cap: 1000.0
