"""Readers of RGB-D frames: images, depth maps, poses and intrinsics, with validation.

Every reader raises :class:`DataError` naming the file and the problem instead of letting a bad file
surface as a numpy error several calls later.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dmm_align.data.errors import DataError

__all__ = [
    "Frame",
    "read_color",
    "read_gray",
    "read_depth",
    "read_pose",
    "read_intrinsics",
    "check_rigid",
    "check_depth_matches",
]

_PNG_END = b"IEND\xaeB`\x82"
_JPEG_END = b"\xff\xd9"


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame on disk.

    Attributes:
        index: frame number within its sequence.
        color_file: colour image path.
        depth_file: uint16 depth image path (millimetres unless the dataset says otherwise).
        pose: (4, 4) camera-to-world transform, metres.
    """

    index: int
    color_file: Path
    depth_file: Path
    pose: np.ndarray


def _check_complete(path: Path) -> None:
    """Rejects missing, empty and truncated PNG / JPEG files (OpenCV decodes a cut JPEG silently)."""
    if not path.is_file():
        raise DataError(path, "file not found")
    size = path.stat().st_size
    if size == 0:
        raise DataError(path, "file is empty")
    with path.open("rb") as handle:
        handle.seek(max(0, size - 16))
        tail = handle.read()
    suffix = path.suffix.lower()
    if suffix == ".png" and not tail.rstrip(b"\x00").endswith(_PNG_END):
        raise DataError(path, "PNG file is truncated (no IEND chunk at its end)")
    if suffix in (".jpg", ".jpeg") and _JPEG_END not in tail:
        raise DataError(path, "JPEG file is truncated (no end-of-image marker)")


def _imread(path: Path, flags: int) -> np.ndarray:
    _check_complete(path)
    image = cv2.imread(str(path), flags)
    if image is None:
        raise DataError(path, "cannot be decoded as an image")
    return image


def read_color(path: Path) -> np.ndarray:
    """Reads an 8-bit colour image as (H, W, 3) RGB uint8."""
    image = _imread(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_gray(path: Path) -> np.ndarray:
    """Reads an image as (H, W) uint8 grayscale."""
    return _imread(Path(path), cv2.IMREAD_GRAYSCALE)


def read_depth(path: Path, depth_scale: float = 1000.0, invalid_values: tuple[int, ...] = (0, 65535)) -> np.ndarray:
    """Reads a 16-bit depth image.

    Args:
        path: the depth PNG.
        depth_scale: raw units per metre (1000 for millimetres).
        invalid_values: raw values that mark missing depth (7-Scenes: 65535; 3DMatch copies: 0).

    Returns:
        (H, W) float32 depth in metres, 0 where invalid.
    """
    path = Path(path)
    raw = _imread(path, cv2.IMREAD_ANYDEPTH)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DataError(path, f"expected a single-channel uint16 depth image, got dtype {raw.dtype} and shape {raw.shape}")
    invalid = np.isin(raw, np.asarray(invalid_values, dtype=np.uint16))
    depth = raw.astype(np.float32) / depth_scale
    depth[invalid] = 0.0
    return depth


def check_rigid(matrix: np.ndarray, path: Path | str, tolerance: float) -> np.ndarray:
    """Checks that a (4, 4) matrix is a finite rigid transform within ``tolerance``; returns it as float64.

    Real poses are orthonormal only to about 1e-4, so the tolerance is configuration.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise DataError(path, f"expected a 4x4 matrix, got shape {matrix.shape}")
    if not np.isfinite(matrix).all():
        raise DataError(path, "pose contains NaN or inf")
    rotation = matrix[:3, :3]
    ortho = np.abs(rotation.T @ rotation - np.eye(3)).max()
    det = np.linalg.det(rotation)
    bottom = np.abs(matrix[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    if ortho > tolerance or abs(det - 1.0) > tolerance or bottom > tolerance:
        raise DataError(
            path,
            f"pose is not rigid: |R^T R - I| = {ortho:.2e}, det R = {det:.6f}, bottom row {matrix[3].tolist()} "
            f"(tolerance {tolerance:g}, data.pose_tolerance)",
        )
    return matrix


def read_pose(path: Path, tolerance: float = 1e-2) -> np.ndarray:
    """Reads a 4x4 whitespace-separated camera-to-world pose and checks that it is rigid."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except ValueError as error:
        raise DataError(path, f"cannot parse a 4x4 matrix: {error}") from None
    return check_rigid(matrix, path, tolerance)


def read_intrinsics(path: Path) -> np.ndarray:
    """Reads a 3x3 camera matrix from text (rows of whitespace-separated numbers)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "intrinsics file not found (give the intrinsics in the data config instead)")
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except ValueError as error:
        raise DataError(path, f"cannot parse a 3x3 matrix: {error}") from None
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all() or matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise DataError(path, f"expected a finite 3x3 camera matrix with positive focal lengths, got {matrix.tolist()}")
    return matrix


def check_depth_matches(depth: np.ndarray, depth_file: Path, image_shape: tuple[int, int], image_file: Path) -> None:
    """Rejects a depth map whose size differs from its image's."""
    if depth.shape[:2] != tuple(image_shape[:2]):
        raise DataError(
            depth_file,
            f"depth is {depth.shape[1]}x{depth.shape[0]} but its image {Path(image_file).name} is "
            f"{image_shape[1]}x{image_shape[0]}",
        )
