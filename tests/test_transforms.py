"""Per-sample transforms: clustered occlusion at the asked ratio, pair-consistent augmentation, point caps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dmm_align.data.transforms import augment_cloud, cap_points, occlude_cloud, random_rotation


def room_cloud(n: int = 20000, seed: int = 0) -> np.ndarray:
    """Points on the five walls of a 4 x 3 x 2.5 m box (a fused indoor fragment, roughly). (n, 3)."""
    rng = np.random.default_rng(seed)
    u, v = rng.random(n), rng.random(n)
    wall = rng.integers(0, 5, n)
    points = np.zeros((n, 3))
    points[wall == 0] = np.stack([4 * u, 3 * v, np.full(n, 2.5)], 1)[wall == 0]
    points[wall == 1] = np.stack([4 * u, np.zeros(n), 2.5 * v], 1)[wall == 1]
    points[wall == 2] = np.stack([4 * u, np.full(n, 3.0), 2.5 * v], 1)[wall == 2]
    points[wall == 3] = np.stack([np.zeros(n), 3 * u, 2.5 * v], 1)[wall == 3]
    points[wall == 4] = np.stack([np.full(n, 4.0), 3 * u, 2.5 * v], 1)[wall == 4]
    return points.astype(np.float32)


def removed_mask(points: np.ndarray, kept: np.ndarray) -> np.ndarray:
    distances, _ = cKDTree(kept).query(points, k=1)
    return distances > 0


def neighbour_agreement(points: np.ndarray, removed: np.ndarray) -> float:
    """Share of removed points whose nearest other point was removed too (uniform thinning: ~ the ratio)."""
    _, neighbours = cKDTree(points).query(points[removed], k=2)
    return float(removed[neighbours[:, 1]].mean())


@pytest.mark.parametrize("ratio", [0.1, 0.3, 0.6])
def test_occlusion_removes_clustered_points_at_ratio(ratio: float) -> None:
    points = room_cloud()
    kept = occlude_cloud(points, ratio, np.random.default_rng(1), ball_radius=0.15)
    removed = removed_mask(points, kept)
    share = removed.mean()
    assert ratio <= share <= ratio + 0.01
    assert len(kept) == (~removed).sum()
    np.testing.assert_array_equal(kept, points[~removed])  # order kept, no point moved
    # Holes, not thinning: a removed point's neighbour is almost always removed too.
    uniform = np.zeros(len(points), bool)
    uniform[np.random.default_rng(2).choice(len(points), removed.sum(), replace=False)] = True
    assert neighbour_agreement(points, removed) > 0.85
    assert neighbour_agreement(points, uniform) < ratio + 0.1


def test_occlusion_edge_cases() -> None:
    points = room_cloud(500)
    rng = np.random.default_rng(0)
    assert occlude_cloud(points, 0.0, rng) is points
    assert len(occlude_cloud(points[:0], 0.5, rng)) == 0
    with pytest.raises(ValueError, match="occlusion.ratio"):
        occlude_cloud(points, 0.99, rng)
    first = occlude_cloud(points, 0.4, np.random.default_rng(7))
    np.testing.assert_array_equal(first, occlude_cloud(points, 0.4, np.random.default_rng(7)))


def test_random_rotation_is_bounded_rotation() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        rotation = random_rotation(0.2, rng)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        assert np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)) <= 0.2 + 1e-9


@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_augmentation_keeps_the_pair_consistent(noise: float) -> None:
    points = room_cloud(3000).astype(np.float64)
    cloud_to_image = np.eye(4)
    cloud_to_image[:3, :3] = random_rotation(1.0, np.random.default_rng(3))
    cloud_to_image[:3, 3] = [0.2, -0.1, 1.5]
    moved, new_truth = augment_cloud(points, cloud_to_image, np.random.default_rng(4), 0.18, 0.058, noise)
    assert moved.dtype == np.float32 and moved.shape == points.shape
    before = points @ cloud_to_image[:3, :3].T + cloud_to_image[:3, 3]
    after = moved.astype(np.float64) @ new_truth[:3, :3].T + new_truth[:3, 3]
    bound = np.sqrt(3) * noise / 2 + 1e-5  # the jitter (uniform, full width `noise`) plus float32 rounding
    assert np.abs(np.linalg.norm(after - before, axis=1)).max() <= bound
    assert np.abs(moved - points).max() > 0.01  # the cloud did move
    np.testing.assert_allclose(new_truth[:3, :3].T @ new_truth[:3, :3], np.eye(3), atol=1e-9)


def test_cap_points() -> None:
    points = np.arange(300, dtype=np.float32).reshape(100, 3)
    rng = np.random.default_rng(0)
    assert cap_points(points, None, rng) is points
    assert cap_points(points, 100, rng) is points
    capped = cap_points(points, 30, rng)
    assert capped.shape == (30, 3)
    rows = capped[:, 0] / 3
    assert np.all(np.diff(rows) > 0)  # a subset, order kept, no repeats
    np.testing.assert_array_equal(capped, points[rows.astype(int)])
