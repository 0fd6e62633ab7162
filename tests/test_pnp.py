"""PnP-RANSAC wrapper and the ``ransac_p3p`` pose solver."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dmm_align.geometry import (
    apply_transform,
    backproject,
    inverse_transform,
    project,
    random_rigid_transform,
    rotation_error_deg,
    translation_error,
)
from dmm_align.geometry.pnp import solve_pnp_ransac
from dmm_align.models.pose_solvers import PoseSolver, RansacP3P
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, PoseEstimate

K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
WIDTH, HEIGHT = 640, 480


def synthetic(count: int, outlier_fraction: float = 0.0, seed: int = 0):
    """GT pose, cloud-frame points and their pixels; outliers are random pixels >= 20 px from the truth."""
    g = torch.Generator().manual_seed(seed)
    transform = random_rigid_transform(math.pi, 1.0, generator=g, dtype=torch.float64)
    size = torch.tensor([WIDTH - 1.0, HEIGHT - 1.0], dtype=torch.float64)
    pixels = torch.rand(count, 2, generator=g, dtype=torch.float64) * size
    depth = torch.rand(count, generator=g, dtype=torch.float64) * 4.0 + 1.0
    cam = backproject(pixels, depth, K)
    points = apply_transform(cam, inverse_transform(transform))
    num_outliers = int(round(outlier_fraction * count))
    observed = pixels.clone()
    for i in range(num_outliers):
        while True:
            candidate = torch.rand(2, generator=g, dtype=torch.float64) * size
            if torch.linalg.norm(candidate - pixels[i]) > 20.0:
                observed[i] = candidate
                break
    is_outlier = torch.zeros(count, dtype=torch.bool)
    is_outlier[:num_outliers] = True
    return transform, observed, points, is_outlier


def assert_pose_close(estimate: torch.Tensor, reference: torch.Tensor) -> None:
    assert float(rotation_error_deg(estimate, reference)) < 0.1
    assert float(translation_error(estimate, reference)) < 1e-3


@pytest.mark.parametrize("outlier_fraction", [0.0, 0.5])
def test_recovers_gt_pose(outlier_fraction):
    transform, pixels, points, is_outlier = synthetic(200, outlier_fraction, seed=1)
    estimate, inliers = solve_pnp_ransac(pixels, points, K)
    assert estimate is not None
    assert estimate.shape == (4, 4) and estimate.dtype == torch.float64
    assert_pose_close(estimate, transform)
    assert inliers.shape == (200,) and inliers.dtype == torch.bool
    assert torch.equal(inliers, ~is_outlier)


def test_numpy_and_float32_inputs():
    transform, pixels, points, _ = synthetic(60, 0.2, seed=2)
    estimate, _ = solve_pnp_ransac(pixels.numpy(), points.float().numpy(), K.numpy())
    assert estimate is not None
    assert float(rotation_error_deg(estimate, transform)) < 0.1
    estimate32, _ = solve_pnp_ransac(pixels.float(), points.float(), K.float())
    assert estimate32 is not None and estimate32.dtype == torch.float64


def test_deterministic_with_seed():
    _, pixels, points, _ = synthetic(80, 0.6, seed=3)
    first, first_inliers = solve_pnp_ransac(pixels, points, K, iterations=500, seed=7)
    second, second_inliers = solve_pnp_ransac(pixels, points, K, iterations=500, seed=7)
    assert first is not None and second is not None
    assert torch.equal(first, second) and torch.equal(first_inliers, second_inliers)


@pytest.mark.parametrize("count", [0, 1, 3])
def test_too_few_correspondences_fail(count):
    _, pixels, points, _ = synthetic(10, seed=4)
    estimate, inliers = solve_pnp_ransac(pixels[:count], points[:count], K)
    assert estimate is None
    assert inliers.shape == (count,) and not inliers.any()


@pytest.mark.parametrize("where", ["pixels", "points", "intrinsics"])
def test_non_finite_input_fails(where):
    _, pixels, points, _ = synthetic(30, seed=5)
    intrinsics = K.clone()
    {"pixels": pixels, "points": points, "intrinsics": intrinsics}[where][0, 0] = float("nan")
    estimate, inliers = solve_pnp_ransac(pixels, points, intrinsics)
    assert estimate is None and not inliers.any()
    points[1, 1] = float("inf")
    assert solve_pnp_ransac(pixels, points, K)[0] is None


def test_garbage_never_raises():
    g = np.random.default_rng(6)
    pixels = g.uniform(0, 640, (40, 2))
    points = g.uniform(-1, 1, (40, 3))
    estimate, inliers = solve_pnp_ransac(pixels, points, K, iterations=2000)
    assert estimate is None or (estimate.shape == (4, 4) and torch.isfinite(estimate).all())
    assert inliers.shape == (40,)
    degenerate = np.zeros((10, 3))  # all points at one spot: OpenCV may fail or return nonsense
    estimate, _ = solve_pnp_ransac(pixels[:10], degenerate, K, iterations=200)
    assert estimate is None or torch.isfinite(estimate).all()


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        solve_pnp_ransac(torch.zeros(5, 3), torch.zeros(5, 3), K)
    with pytest.raises(ValueError):
        solve_pnp_ransac(torch.zeros(5, 2), torch.zeros(4, 3), K)


# ------------------------------------------------------------------------------------------ pose solver


def test_registered_and_interface():
    assert AXES["pose_solver"].get("ransac_p3p") is RansacP3P
    solver = RansacP3P()
    assert isinstance(solver, PoseSolver) and isinstance(solver, torch.nn.Module)
    assert solver.source == "ransac"
    settings = (solver.iterations, solver.reprojection_error, solver.confidence, solver.seed)
    assert settings == (50000, 8.0, 0.99, 0)
    cheap = solver.with_iterations(1000)
    assert isinstance(cheap, RansacP3P) and cheap.iterations == 1000 and solver.iterations == 50000
    assert cheap.reprojection_error == solver.reprojection_error and cheap.seed == solver.seed
    with pytest.raises(TypeError):
        PoseSolver()  # abstract


def test_iterations_override_per_call(monkeypatch):
    import dmm_align.models.pose_solvers as module

    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs["iterations"])
        return solve_pnp_ransac(*args, **kwargs)

    monkeypatch.setattr(module, "solve_pnp_ransac", spy)
    _, pixels, points, _ = synthetic(20, seed=15)
    correspondences = Correspondences(
        pixels, points, torch.ones(20, dtype=torch.float64), torch.zeros(20, dtype=torch.long)
    )
    solver = RansacP3P(iterations=3000)
    assert solver(correspondences, K[None], 1).success.tolist() == [True]
    assert solver(correspondences, K[None], 1, iterations=100).success.tolist() == [True]
    assert seen == [3000, 100] and solver.iterations == 3000


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_solver_with_empty_sample(dtype):
    parts, truths = [], []
    for b, seed in [(0, 10), (2, 11)]:
        transform, pixels, points, _ = synthetic(100, 0.3, seed=seed)
        weights = torch.rand(100, generator=torch.Generator().manual_seed(seed)) + 0.1
        index = torch.full((100,), b)
        parts.append(Correspondences(pixels.to(dtype), points.to(dtype), weights.to(dtype), index))
        truths.append(transform)
    correspondences = Correspondences.cat(parts)
    intrinsics = K.to(dtype).expand(3, 3, 3)
    pose = RansacP3P(iterations=5000)(correspondences, intrinsics, batch_size=3)
    assert isinstance(pose, PoseEstimate) and pose.source == "ransac"
    assert pose.transform.shape == (3, 4, 4) and pose.transform.dtype == dtype
    assert pose.success.tolist() == [True, False, True]
    assert torch.equal(pose.transform[1], torch.eye(4, dtype=dtype))
    assert pose.num_inliers is not None and pose.num_inliers.tolist() == [70, 0, 70]
    for b, truth in zip((0, 2), truths):
        assert float(rotation_error_deg(pose.transform[b].double(), truth)) < 0.1
        assert float(translation_error(pose.transform[b].double(), truth)) < 1e-3


def test_zero_weights_are_excluded():
    transform, pixels, points, is_outlier = synthetic(60, 0.5, seed=12)
    weights = (~is_outlier).double()
    correspondences = Correspondences(pixels, points, weights, torch.zeros(60, dtype=torch.long))
    pose = RansacP3P(iterations=2000)(correspondences, K[None], batch_size=1)
    assert pose.success.tolist() == [True] and int(pose.num_inliers[0]) == 30
    assert_pose_close(pose.transform[0], transform)
    three = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    few = Correspondences(pixels[:6], points[:6], three, torch.zeros(6, dtype=torch.long))
    assert RansacP3P()(few, K[None], batch_size=1).success.tolist() == [False]


def test_solver_on_empty_batch_and_nan():
    pose = RansacP3P()(Correspondences.empty(), K.float().expand(2, 3, 3), batch_size=2)
    assert pose.success.tolist() == [False, False]
    assert torch.equal(pose.transform, torch.eye(4).expand(2, 4, 4))
    _, pixels, points, _ = synthetic(20, seed=13)
    pixels[3] = float("nan")
    correspondences = Correspondences(
        pixels, points, torch.ones(20, dtype=torch.float64), torch.zeros(20, dtype=torch.long)
    )
    assert RansacP3P()(correspondences, K[None], batch_size=1).success.tolist() == [False]


def test_projection_consistency_of_estimate():
    transform, pixels, points, _ = synthetic(50, seed=14)
    estimate, _ = solve_pnp_ransac(pixels, points, K)
    reprojected, _ = project(apply_transform(points, estimate), K)
    assert float((reprojected - pixels).abs().max()) < 1e-3
