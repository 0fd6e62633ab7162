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
    "apply_transform",
    "backproject",
    "compose",
    "depth_to_points",
    "geometric_state",
    "inverse_transform",
    "make_transform",
    "pixel_grid",
    "project",
    "random_rigid_transform",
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
