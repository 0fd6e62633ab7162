# The differentiable hinge with 3D and 2D residual offsets (Table 5, "+ 3D + 2D offset"): MLP_x corrects the
# points, MLP_u the pixels; the rest as offset3d.
defaults:
  - offset3d
  - _self_

_target_: dmm_align.models.hinge.Offset3D2DHinge
