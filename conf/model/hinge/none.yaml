# No differentiable hinge: the correspondences pass through unchanged; a loop round's pose, when a later
# stage reads it, is PnP-RANSAC on the round's correspondences (no gradient into the matcher).
_target_: dmm_align.models.identity.NoHinge
# a training-time budget for the rounds' poses (the evaluated pose uses the protocol's iterations)
iterations: 1000
reprojection_error: ${protocol.ransac_px}
confidence: 0.99
seed: ${seed}
