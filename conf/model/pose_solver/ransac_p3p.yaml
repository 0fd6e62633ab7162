# The evaluation protocol's solver: OpenCV solvePnPRansac, P3P, 8 px, zero distortion, no refinement.
_target_: dmm_align.models.pose_solvers.RansacP3P
iterations: ${protocol.ransac_iterations}
reprojection_error: ${protocol.ransac_px}
confidence: 0.99
seed: ${seed}
