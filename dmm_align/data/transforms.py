"""Per-sample data transforms: training augmentation and the occlusion degradation (paper Fig. 4)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["random_rotation", "augment_cloud", "occlude_cloud", "cap_points"]


def random_rotation(max_angle: float, rng: np.random.Generator) -> np.ndarray:
    """A rotation about a uniform random axis by an angle uniform in [0, max_angle] radians. (3, 3)."""
    axis = rng.normal(size=3)
    axis /= max(np.linalg.norm(axis), 1e-12)
    angle = rng.uniform(0.0, max_angle)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def augment_cloud(
    points: np.ndarray,
    cloud_to_image: np.ndarray,
    rng: np.random.Generator,
    max_angle: float,
    translation_sigma: float,
    point_noise: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The reference training augmentation: a small random rigid motion of the cloud plus point jitter.

    The cloud moves by A = (R, t) about its centroid and the ground truth follows, ``T' = T A^-1``, so the
    pair stays consistent.

    Args:
        points: (N, 3) cloud.
        cloud_to_image: (4, 4) ground truth.
        rng: random generator.
        max_angle: rotation bound, radians (reference: 0.1 pi / sqrt(3)).
        translation_sigma: per-axis Gaussian sigma of the translation, metres (reference: 0.1 / sqrt(3)).
        point_noise: full width of the uniform per-coordinate jitter, metres (reference: 0.005 = +-2.5 mm).

    Returns:
        The moved cloud (N, 3) float32 and the new ground truth (4, 4).
    """
    rotation = random_rotation(max_angle, rng)
    center = points.mean(axis=0)
    motion = np.eye(4)
    motion[:3, :3] = rotation
    motion[:3, 3] = center - rotation @ center + rng.normal(scale=translation_sigma, size=3)
    moved = points @ motion[:3, :3].T + motion[:3, 3]
    moved = moved + (rng.random(points.shape) - 0.5) * point_noise
    return moved.astype(np.float32), cloud_to_image @ np.linalg.inv(motion)


def occlude_cloud(
    points: np.ndarray, ratio: float, rng: np.random.Generator, ball_radius: float = 0.15
) -> np.ndarray:
    """Removes the points inside random local balls until at least ``ratio`` of the cloud is gone.

    Ball centres are drawn from the remaining points, so the removed points form spatial clusters (holes),
    not a uniform thinning.

    Args:
        points: (N, 3).
        ratio: share to remove, in [0, 0.95].
        rng: random generator.
        ball_radius: radius of each removed ball, metres.

    Returns:
        (M, 3) remaining points, M <= (1 - ratio) N.
    """
    if not 0.0 <= ratio <= 0.95:
        raise ValueError(f"data.occlusion.ratio must lie in [0, 0.95], got {ratio}")
    if ratio == 0.0 or len(points) == 0:
        return points
    tree = cKDTree(points)
    keep = np.ones(len(points), dtype=bool)
    target = int(np.ceil(ratio * len(points)))
    removed = 0
    while removed < target:
        center = points[rng.choice(np.flatnonzero(keep))]
        inside = np.asarray(tree.query_ball_point(center, ball_radius), dtype=np.int64)
        inside = inside[keep[inside]]
        keep[inside] = False
        removed += len(inside)
    return points[keep]


def cap_points(points: np.ndarray, cap: int | None, rng: np.random.Generator) -> np.ndarray:
    """A random subset of at most ``cap`` points (order kept); all points when ``cap`` is None."""
    if cap is None or len(points) <= cap:
        return points
    return points[np.sort(rng.choice(len(points), size=cap, replace=False))]
