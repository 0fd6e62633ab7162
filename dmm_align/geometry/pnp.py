"""PnP-RANSAC as the evaluation protocol runs it (OpenCV P3P, no refinement step).

The wrapper never raises on bad data: too few correspondences, non-finite input, an OpenCV error or a
non-finite result are all a failed registration, returned as ``None``.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

from dmm_align.geometry.se3 import make_transform

__all__ = ["solve_pnp_ransac", "solve_pnp_iterative", "MIN_PNP_CORRESPONDENCES"]

MIN_PNP_CORRESPONDENCES = 4
"""OpenCV's solvePnPRansac asserts at least four correspondences."""


def _as_float64(array: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(array, Tensor):
        array = array.detach().cpu().to(torch.float64).numpy()
    return np.ascontiguousarray(np.asarray(array, dtype=np.float64))


def solve_pnp_ransac(
    pixels: Tensor | np.ndarray,
    points: Tensor | np.ndarray,
    intrinsics: Tensor | np.ndarray,
    iterations: int = 50000,
    reprojection_error: float = 8.0,
    confidence: float = 0.99,
    flags: int = cv2.SOLVEPNP_P3P,
    seed: int | None = 0,
) -> tuple[Tensor | None, Tensor]:
    """Estimates the cloud-to-camera pose from 2D-3D correspondences with ``cv2.solvePnPRansac``.

    Zero distortion; pixel coordinates are (x=col, y=row). OpenCV fits the minimal samples with ``flags``
    and, for P3P, re-fits the final inlier set with EPnP (its own behaviour; no extra refinement here).

    Args:
        pixels: (N, 2) pixel coordinates (x, y).
        points: (N, 3) points in the cloud frame.
        intrinsics: (3, 3) camera matrix.
        iterations: RANSAC iterations (``iterationsCount``).
        reprojection_error: inlier threshold in pixels.
        confidence: RANSAC confidence.
        flags: minimal solver (``cv2.SOLVEPNP_*``).
        seed: seeds OpenCV's RNG before the call (determinism); None leaves it alone.

    Returns:
        transform: (4, 4) float64 CPU cloud-to-camera transform, or None when the registration failed.
        inliers: (N,) bool CPU mask of RANSAC inliers (all False on failure).

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        >>> points = torch.rand(50, 3, generator=torch.Generator().manual_seed(0)) + torch.tensor([0, 0, 2.0])
        >>> pixels = (points @ K.T)[:, :2] / points[:, 2:]
        >>> transform, inliers = solve_pnp_ransac(pixels, points, K)
        >>> bool(torch.allclose(transform, torch.eye(4, dtype=torch.float64), atol=1e-4)), int(inliers.sum())
        (True, 50)
    """
    pixels_np = _as_float64(pixels)
    points_np = _as_float64(points)
    intrinsics_np = _as_float64(intrinsics)
    if pixels_np.ndim != 2 or pixels_np.shape[1] != 2 or points_np.shape != (pixels_np.shape[0], 3):
        raise ValueError(f"need pixels (N, 2) and points (N, 3); got {pixels_np.shape} and {points_np.shape}")
    if intrinsics_np.shape != (3, 3):
        raise ValueError(f"need intrinsics (3, 3); got {intrinsics_np.shape}")
    count = pixels_np.shape[0]
    inliers = torch.zeros(count, dtype=torch.bool)
    finite = all(np.isfinite(array).all() for array in (pixels_np, points_np, intrinsics_np))
    if count < MIN_PNP_CORRESPONDENCES or not finite:
        return None, inliers

    if seed is not None:
        cv2.setRNGSeed(int(seed))
    try:
        # Classic overload: (retval, rvec, tvec, inliers); the USAC overload (params=) returns five values.
        result = cv2.solvePnPRansac(
            points_np,
            pixels_np,
            intrinsics_np,
            np.zeros(5, dtype=np.float64),
            iterationsCount=int(iterations),
            reprojectionError=float(reprojection_error),
            confidence=float(confidence),
            flags=int(flags),
        )
    except cv2.error:
        return None, inliers
    ok, rvec, tvec, inlier_index = result[0], result[-3], result[-2], result[-1]
    if not ok or rvec is None or tvec is None:
        return None, inliers
    rvec = np.asarray(rvec, dtype=np.float64).reshape(3)
    tvec = np.asarray(tvec, dtype=np.float64).reshape(3)
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return None, inliers
    rotation, _ = cv2.Rodrigues(rvec)
    transform = make_transform(torch.from_numpy(np.ascontiguousarray(rotation)), torch.from_numpy(tvec))
    if not torch.isfinite(transform).all():
        return None, inliers
    if inlier_index is not None and len(inlier_index) > 0:
        inliers[torch.from_numpy(np.asarray(inlier_index, dtype=np.int64).reshape(-1))] = True
    return transform, inliers


def solve_pnp_iterative(
    pixels: Tensor | np.ndarray, points: Tensor | np.ndarray, intrinsics: Tensor | np.ndarray, initial: Tensor
) -> Tensor | None:
    """OpenCV's iterative (Levenberg-Marquardt) ``solvePnP`` from ``initial``, zero distortion, unweighted:
    the reference a weighted differentiable PnP is checked against.

    Args:
        pixels: (K, 2) pixel coordinates (x, y).
        points: (K, 3) points in the cloud frame.
        intrinsics: (3, 3).
        initial: (4, 4) the starting cloud-to-camera pose (``useExtrinsicGuess``).

    Returns:
        (4, 4) float64 pose, None when OpenCV fails.
    """
    rvec, _ = cv2.Rodrigues(_as_float64(initial[:3, :3]))
    tvec = _as_float64(initial[:3, 3]).reshape(3, 1).copy()
    try:
        ok, rvec, tvec = cv2.solvePnP(
            _as_float64(points), _as_float64(pixels), _as_float64(intrinsics), np.zeros(5), rvec, tvec,
            useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE,
        )
    except cv2.error:
        return None
    if not ok:
        return None
    rotation, _ = cv2.Rodrigues(rvec)
    return make_transform(torch.from_numpy(np.ascontiguousarray(rotation)), torch.from_numpy(np.asarray(tvec).reshape(3)))
