"""Pure, typed geometry: SE(3), projection, alignment and the pose-induced state."""

from dmm_align.geometry.alignment import weighted_procrustes
from dmm_align.geometry.camera import (
    backproject,
    depth_to_points,
    pixel_grid,
    project,
    sample_depth,
    scale_intrinsics,
    zbuffer,
)
# The solver itself stays ``dmm_align.geometry.dpnp.dpnp``: a package attribute named ``dpnp`` would shadow the
# submodule (``import dmm_align.geometry.dpnp as m`` and mock.patch paths would then find the function).
from dmm_align.geometry.dpnp import DPnPFailure, DPnPResult, initial_pose_ransac, reprojection_residuals
from dmm_align.geometry.se3 import (
    apply_transform,
    compose,
    inverse_transform,
    make_transform,
    random_rigid_transform,
    rigidity_error,
    rotation_error_deg,
    se3_exp,
    so3_exp,
    translation_error,
)
from dmm_align.geometry.state import geometric_state, zbuffer_batch

__all__ = [
    "DPnPFailure",
    "DPnPResult",
    "apply_transform",
    "backproject",
    "compose",
    "depth_to_points",
    "geometric_state",
    "initial_pose_ransac",
    "inverse_transform",
    "make_transform",
    "pixel_grid",
    "project",
    "random_rigid_transform",
    "reprojection_residuals",
    "rigidity_error",
    "rotation_error_deg",
    "sample_depth",
    "scale_intrinsics",
    "se3_exp",
    "so3_exp",
    "translation_error",
    "weighted_procrustes",
    "zbuffer",
    "zbuffer_batch",
]
