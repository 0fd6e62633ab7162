# The differentiable hinge with a 3D residual offset (Table 5, "+ 3D offset"): MLP_x on [f_i, f_j, x_j, K^-1 u_i]
# corrects each matched point, weighted DPnP (Levenberg-Marquardt, IFT gradient) solves the round's pose from
# the soft weights, and L_pose = ||R - R_gt||_F^2 + ||t - t_gt||^2 trains the matcher through them.
_target_: dmm_align.models.hinge.Offset3DHinge
feature_dim: ${scale.feature_dim_f}
hidden_dim: 64
# the largest offset per axis: a voxel (metres) and a quarter of a fine patch (original-image pixels)
offset_scale_3d: ${scale.voxel_size}
offset_scale_2d: 4.0
# the heads read detached features: the pose loss reaches the matcher through the weights
detach_features: true
# optimizer steps before L_pose is on (an untrained matcher's pose is noise); its gradient, where it enters
# DPnP, is clipped per sample to this L2 norm, apart from the other losses'
pose_warmup_steps: 300
pose_grad_clip: 1.0
# DPnP: Levenberg-Marquardt iterations, Huber threshold in pixels (null: least squares)
iterations: 10
huber: ${protocol.ransac_px}
damping: 1.0e-3
# round 0's initial pose (no gradient): PnP-RANSAC on the init_top highest-weight matches; later rounds start
# from the previous round's pose
init_top: 200
init_iterations: 1000
reprojection_error: ${protocol.ransac_px}
seed: ${seed}
