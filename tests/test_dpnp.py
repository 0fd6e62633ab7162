"""DPnP: the IFT gradient, accuracy against OpenCV, degenerate input, pixel convention, batching, dtypes."""

from __future__ import annotations

import doctest
import math

import cv2
import numpy as np
import pytest
import torch

import dmm_align.geometry.dpnp as dpnp_module
from dmm_align.geometry import (
    apply_transform,
    backproject,
    inverse_transform,
    make_transform,
    random_rigid_transform,
    so3_exp,
)
from dmm_align.geometry.dpnp import DPnPFailure, dpnp, initial_pose_ransac, reprojection_residuals
from dmm_align.geometry.pnp import solve_pnp_iterative

F64 = torch.float64
# Non-square pixels and an off-centre principal point, so that a (row, column) mix-up cannot cancel out.
K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 560.0, 230.0], [0.0, 0.0, 1.0]], dtype=F64)
SIZE = torch.tensor([639.0, 479.0], dtype=F64)


def scene(count: int, noise: float = 1.0, outlier_fraction: float = 0.0, seed: int = 0):
    """GT cloud-to-camera pose, observed pixels, cloud points, weights (outliers 0.05) and the outlier mask.

    Inlier pixels are the projections plus Gaussian noise (``noise`` px per axis); outliers are random pixels
    at least 20 px from their projection.
    """
    g = torch.Generator().manual_seed(seed)
    transform = random_rigid_transform(math.pi, 1.0, generator=g, dtype=F64)
    pixels = torch.rand(count, 2, generator=g, dtype=F64) * SIZE
    depth = torch.rand(count, generator=g, dtype=F64) * 4.0 + 1.0
    points = apply_transform(backproject(pixels, depth, K), inverse_transform(transform))
    observed = pixels + noise * torch.randn(count, 2, generator=g, dtype=F64)
    outliers = torch.zeros(count, dtype=torch.bool)
    for i in range(int(round(outlier_fraction * count))):
        outliers[i] = True
        while True:
            candidate = torch.rand(2, generator=g, dtype=F64) * SIZE
            if torch.linalg.norm(candidate - pixels[i]) > 20.0:
                observed[i] = candidate
                break
    weights = torch.where(outliers, 0.05, 1.0).to(F64)
    return transform, observed, points, weights, outliers


def perturbed(transform: torch.Tensor, degrees: float, metres: float, seed: int = 0) -> torch.Tensor:
    """``transform`` rotated by exactly ``degrees`` about a random axis and shifted by exactly ``metres``."""
    g = torch.Generator().manual_seed(seed + 1000)
    axis = torch.randn(3, generator=g, dtype=F64)
    shift = torch.randn(3, generator=g, dtype=F64)
    rotation = so3_exp(axis / axis.norm() * math.radians(degrees)) @ transform[:3, :3]
    return make_transform(rotation, transform[:3, 3] + shift / shift.norm() * metres)


def rotation_gap(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest rotation difference in radians, ``|R_a - R_b|_F / sqrt 2`` (precise near zero, unlike acos)."""
    return float(((a[..., :3, :3] - b[..., :3, :3]).flatten(-2).norm(dim=-1) / math.sqrt(2.0)).max())


def translation_gap(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a[..., :3, 3] - b[..., :3, 3]).norm(dim=-1).max())


def opencv_iterative(pixels: torch.Tensor, points: torch.Tensor, guess: torch.Tensor) -> torch.Tensor:
    """``cv2.solvePnP(SOLVEPNP_ITERATIVE)``, zero distortion, from ``guess`` (useExtrinsicGuess)."""
    transform = solve_pnp_iterative(pixels, points, K, guess)
    assert transform is not None
    return transform


def small_problem(seed: int = 3, count: int = 10, noise: float = 0.7):
    transform, pixels, points, _, _ = scene(count, noise=noise, seed=seed)
    weights = torch.rand(count, generator=torch.Generator().manual_seed(seed), dtype=F64) + 0.5
    start = perturbed(transform, 2.0, 0.05, seed)
    return transform, pixels[None], points[None], weights[None], start[None]


# ----------------------------------------------------------------------------------------------------------
# gradient


@pytest.mark.parametrize("huber", [None, 1.0])
def test_gradcheck_pose_wrt_pixels_points_weights(huber):
    """float64 gradcheck (default tolerances atol 1e-5, rtol 1e-3) at a NON-zero residual: 0.7 px noise on
    10 matches, random weights. At zero residual the pose would not depend on the weights at all."""
    _, pixels, points, weights, start = small_problem()

    def pose(pix, pts, w):
        result = dpnp(pix, pts, w, K, start, iterations=60, huber=huber)
        assert bool(result.success.all()) and bool(result.converged.all())
        return result.transform[:, :3, :]

    inputs = tuple(t.clone().requires_grad_() for t in (pixels, points, weights))
    assert torch.autograd.gradcheck(pose, inputs, eps=1e-6, atol=1e-5, rtol=1e-3)
    # the check is not vacuous: the residual is non-zero and the pose moves with the weights
    result = dpnp(*inputs, K, start, iterations=60, huber=huber)
    assert float(result.cost) > 0.5
    (grad_w,) = torch.autograd.grad(result.transform[:, :3, :].square().sum(), inputs[2])
    assert float(grad_w.abs().max()) > 1e-5


def test_gradient_matches_finite_differences_of_the_full_solve():
    """Directional derivative of a pose loss along a random direction of (pixels, points, weights,
    intrinsics): autograd (one Newton step) vs central differences of the full solve run to convergence
    (100 iterations, tolerance 1e-13), relative error < 1e-6. The Gauss-Newton Hessian in the step is off
    by more than 1e-4 here (residual-curvature terms), which is why the exact Hessian is the default."""
    transform, pixels, points, weights, _ = scene(60, noise=1.0, outlier_fraction=0.2, seed=5)
    start = perturbed(transform, 3.0, 0.05, seed=5)[None]
    inputs = [pixels[None], points[None], weights[None] + 0.2, K[None].clone()]
    g = torch.Generator().manual_seed(0)
    direction = [torch.randn(t.shape, generator=g, dtype=F64) for t in inputs]
    direction[1] = direction[1] * 0.01  # metres
    direction[3] = torch.zeros(1, 3, 3, dtype=F64)
    direction[3][0, :2] = torch.randn(2, 3, generator=g, dtype=F64)
    direction[3][0, 1, 0] = 0.0

    probe = torch.randn(1, 3, 4, generator=g, dtype=F64)

    def loss(tensors, hessian="exact"):  # a fixed linear read-out of the pose: its gradient is dT itself
        result = dpnp(*tensors, start, iterations=100, huber=2.0, tolerance=1e-13, hessian=hessian)
        assert bool(result.success.all()) and bool(result.converged.all())
        return (result.transform[:, :3, :] * probe).sum()

    h = 1e-5  # truncation error O(h^2); the converged solve is reproducible to ~1e-13
    plus = loss([t + h * d for t, d in zip(inputs, direction)])
    minus = loss([t - h * d for t, d in zip(inputs, direction)])
    numeric = float((plus - minus) / (2 * h))
    analytic = {}
    for hessian in ("exact", "gauss_newton"):
        leaves = [t.clone().requires_grad_() for t in inputs]
        grads = torch.autograd.grad(loss(leaves, hessian), leaves)
        analytic[hessian] = float(sum((gr * d).sum() for gr, d in zip(grads, direction)))
    assert abs(numeric) > 1e-3
    assert abs(analytic["exact"] - numeric) < 1e-6 * abs(numeric)
    assert abs(analytic["gauss_newton"] - numeric) > 1e-4 * abs(numeric)


def test_analytic_derivatives_match_autograd():
    """The solver's analytic pieces against autograd (float64, skewed intrinsics, Huber with some residuals
    beyond it): the Jacobian of the residuals w.r.t. a left twist, the exact Hessian of the cost (Gauss-Newton
    + curvature + Huber terms) and the normal matrix from the basis moments of the no-grad iterations."""
    from dmm_align.geometry.dpnp import _camera, _curvature_hessian, _Moments, _normal_matrix, _robust, _terms
    from dmm_align.geometry.se3 import se3_exp

    transform, pixels, points, _, _ = scene(15, noise=2.0, seed=12)
    skewed = K.clone()
    skewed[0, 1] = 3.0
    weights = torch.rand(1, 15, generator=torch.Generator().manual_seed(1), dtype=F64) + 0.5
    focal, offset = _camera(skewed[None], pixels[None])
    huber = 2.0

    def residual(xi):
        return _terms((se3_exp(xi) @ transform)[:, :3], points[None].mT, offset, focal, 1e-3).residual

    def cost(xi):
        rho, _, _ = _robust(residual(xi[None]).square().sum(1), huber)
        return 0.5 * (weights * rho).sum()

    zero = torch.zeros(1, 6, dtype=F64)
    terms = _terms(transform[None, :3], points[None].mT, offset, focal, 1e-3)
    jacobian = torch.autograd.functional.jacobian(residual, zero)[0, :, :, 0]  # (2, K, 6)
    assert torch.allclose(terms.jacobian[0].permute(0, 2, 1), jacobian, rtol=1e-10, atol=1e-8)

    _, first, second = _robust(terms.residual.square().sum(1), huber)
    assert bool((first < 1).any()) and bool((first == 1).any())
    irls = weights * first
    normal = _normal_matrix(terms, irls)
    per_match_jtr = (terms.jacobian * terms.residual[:, :, None]).sum(1)
    exact = normal[:, :6, :6] + _curvature_hessian(terms, focal, irls, per_match_jtr, 2.0 * weights * second)
    reference = torch.autograd.functional.hessian(cost, zero[0])
    assert torch.allclose(exact[0], reference, rtol=1e-10, atol=1e-10 * float(reference.abs().max()))
    assert not torch.allclose(normal[0, :6, :6], reference, rtol=1e-3)  # the curvature terms matter

    moments, moment_cost = _Moments(points[None].mT, offset, focal, weights, 1e-3, huber)(transform[None, :3])
    assert torch.allclose(moments, normal, rtol=1e-10, atol=1e-9 * float(normal.abs().max()))
    assert torch.allclose(moment_cost, cost(zero[0]), rtol=1e-12)


# ----------------------------------------------------------------------------------------------------------
# accuracy


def test_accuracy_matches_opencv_iterative_on_the_inliers():
    """500 matches, 1 px noise, 30 % outliers at weight 0.05, start 5 deg / 10 cm off; DPnP with Huber
    (3 px) within 0.1 deg / 1 mm of OpenCV's SOLVEPNP_ITERATIVE on the inliers alone from the same start."""
    for seed in range(3):
        transform, pixels, points, weights, outliers = scene(500, noise=1.0, outlier_fraction=0.3, seed=seed)
        start = perturbed(transform, 5.0, 0.10, seed)
        reference = opencv_iterative(pixels[~outliers], points[~outliers], start)
        result = dpnp(pixels[None], points[None], weights[None], K, start[None], iterations=20, huber=3.0)
        assert bool(result.success) and bool(result.converged)
        assert math.degrees(rotation_gap(result.transform[0], reference)) < 0.1
        assert translation_gap(result.transform[0], reference) < 1e-3
        # and both are near the truth (the noise alone moves them by well under a degree / a centimetre)
        assert math.degrees(rotation_gap(result.transform[0], transform)) < 0.1
        assert translation_gap(result.transform[0], transform) < 1e-2


def test_planar_points_are_not_degenerate():
    """Coplanar (non-collinear) points are a regular PnP problem (kornia's DLT asserts on them)."""
    g = torch.Generator().manual_seed(4)
    plane = torch.cat([torch.rand(40, 2, generator=g, dtype=F64) - 0.5, torch.zeros(40, 1, dtype=F64)], -1)
    rotation = so3_exp(torch.tensor([0.3, -0.2, 0.1], dtype=F64))
    transform = make_transform(rotation, torch.tensor([0.1, 0, 2.0], dtype=F64))
    pixels = reprojection_residuals(transform[None], torch.zeros(1, 40, 2, dtype=F64), plane[None], K[None])
    result = dpnp(pixels, plane[None], torch.ones(1, 40, dtype=F64), K, perturbed(transform, 5.0, 0.1)[None])
    assert bool(result.success)
    assert rotation_gap(result.transform[0], transform) < 1e-8
    assert translation_gap(result.transform[0], transform) < 1e-8


# ----------------------------------------------------------------------------------------------------------
# degenerate input


def degenerate(case: str, dtype: torch.dtype):
    """(pixels, points, weights, start, expected failure) of one sample."""
    transform, pixels, points, weights, _ = scene(12, noise=0.5, seed=7)
    start = perturbed(transform, 2.0, 0.05, seed=7)
    weights = weights.clone()
    if case == "three_matches":
        weights[3:] = 0.0
        code = DPnPFailure.TOO_FEW_MATCHES
    elif case == "all_weights_zero":
        weights[:] = 0.0
        code = DPnPFailure.TOO_FEW_MATCHES
    elif case == "behind_camera":
        # mirror the camera-frame points through the image plane's origin: same pixels, negative depth
        cam = apply_transform(points, transform)
        points = apply_transform(-cam, inverse_transform(transform))
        code = DPnPFailure.BEHIND_CAMERA
    elif case == "mostly_behind":
        # 8 of 12 behind: 4 in front could still be solved, but they hold less than half of the weight
        cam = apply_transform(points, transform)
        cam[:8] = -cam[:8]
        points = apply_transform(cam, inverse_transform(transform))
        weights[:] = 1.0
        code = DPnPFailure.BEHIND_CAMERA
    elif case == "collinear":
        s = torch.linspace(0.0, 1.0, 12, dtype=F64)[:, None]
        cam = torch.tensor([-0.5, -0.3, 2.0], dtype=F64) + s * torch.tensor([1.0, 0.6, 1.0], dtype=F64)
        points = apply_transform(cam, inverse_transform(transform))
        origin = torch.zeros(1, 12, 2, dtype=F64)
        pixels = reprojection_residuals(transform[None], origin, points[None], K[None])[0]
        code = DPnPFailure.ILL_CONDITIONED
    elif case == "nan_pixel":
        pixels = pixels.clone()
        pixels[2, 0] = math.nan
        code = DPnPFailure.NON_FINITE
    elif case == "inf_point":
        points = points.clone()
        points[5, 2] = math.inf
        code = DPnPFailure.NON_FINITE
    elif case == "nan_weight":
        weights[0] = math.nan
        code = DPnPFailure.NON_FINITE
    else:
        raise ValueError(case)
    return [t.to(dtype) for t in (pixels, points, weights, start)] + [code]


CASES = [
    "three_matches", "all_weights_zero", "behind_camera", "mostly_behind", "collinear", "nan_pixel",
    "inf_point", "nan_weight",
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("case", CASES)
def test_degenerate_sample_is_flagged_with_finite_outputs_and_gradients(case, dtype):
    """The degenerate sample (index 1) fails with its code, returns its start pose, a finite cost and zero
    finite gradients; the healthy sample beside it (index 0) is solved as if alone."""
    bad_pixels, bad_points, bad_weights, bad_start, code = degenerate(case, dtype)
    transform, pixels, points, weights, _ = scene(12, noise=0.5, seed=8)
    good = [t.to(dtype) for t in (pixels, points, weights, perturbed(transform, 2.0, 0.05, seed=8))]
    batch = [torch.stack([a, b]) for a, b in zip(good, (bad_pixels, bad_points, bad_weights, bad_start))]
    leaves = [t.clone().requires_grad_() for t in batch[:3]]
    result = dpnp(*leaves, K.to(dtype), batch[3])

    assert result.success.tolist() == [True, False]
    assert result.failure.tolist() == [DPnPFailure.NONE, int(code)]
    assert not bool(result.converged[1])
    assert torch.equal(result.transform[1].detach(), bad_start)
    for tensor in (result.transform, result.cost):
        assert bool(torch.isfinite(tensor).all())
    assert float(result.cost[1]) == 0.0
    grads = torch.autograd.grad(result.transform.square().sum(), leaves)
    for grad in grads:
        assert bool(torch.isfinite(grad).all())
        assert float(grad[1].abs().max()) == 0.0
    assert float(grads[0][0].abs().max()) > 0.0

    alone = dpnp(*[t[None] for t in good[:3]], K.to(dtype), good[3][None])
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    assert torch.allclose(result.transform[0].detach(), alone.transform[0], atol=tol)


def test_zero_weight_padding_may_hold_nan():
    """Padded matches (weight 0) are ignored even when they hold NaN or inf; no failure, same pose."""
    transform, pixels, points, weights, _ = scene(30, seed=9)
    start = perturbed(transform, 3.0, 0.05, seed=9)[None]
    padded = [torch.cat([t, torch.full((5, *t.shape[1:]), fill, dtype=F64)]) for t, fill in
              ((pixels, math.nan), (points, math.inf), (weights, 0.0))]
    leaves = [t[None].clone().requires_grad_() for t in padded]
    result = dpnp(*leaves, K, start)
    alone = dpnp(pixels[None], points[None], weights[None], K, start)
    assert bool(result.success) and torch.allclose(result.transform.detach(), alone.transform, atol=1e-12)
    grads = torch.autograd.grad(result.transform.sum(), leaves)
    assert all(bool(torch.isfinite(gr).all()) for gr in grads)
    assert float(grads[0][0, 30:].abs().max()) == 0.0


# ----------------------------------------------------------------------------------------------------------
# pixel convention


def test_pixel_order_is_x_column_y_row():
    """A known point: with fx=585, fy=560, c=(320, 230), the camera-frame point (0.1, -0.2, 2) lands at
    column 320 + 585 * 0.05 = 349.25, row 230 - 560 * 0.1 = 174, as cv2.projectPoints says; DPnP recovers
    a pose from OpenCV-projected pixels, and the same pixels with x and y swapped give a far pose or a
    failure."""
    known = torch.tensor([[[0.1, -0.2, 2.0]]], dtype=F64)
    pixel = torch.tensor([[[349.25, 174.0]]], dtype=F64)
    residual = reprojection_residuals(torch.eye(4, dtype=F64)[None], pixel, known, K[None])
    assert torch.allclose(residual, torch.zeros_like(residual), atol=1e-12)
    cv_pixel, _ = cv2.projectPoints(known[0].numpy(), np.zeros(3), np.zeros(3), K.numpy(), np.zeros(5))
    assert np.allclose(cv_pixel.reshape(2), [349.25, 174.0])

    transform, _, points, _, _ = scene(200, seed=11)
    rvec, _ = cv2.Rodrigues(transform[:3, :3].numpy())
    projected, _ = cv2.projectPoints(points.numpy(), rvec, transform[:3, 3].numpy(), K.numpy(), np.zeros(5))
    pixels = torch.from_numpy(projected.reshape(-1, 2))
    start = perturbed(transform, 5.0, 0.1, seed=11)[None]
    weights = torch.ones(1, 200, dtype=F64)
    right = dpnp(pixels[None], points[None], weights, K, start, iterations=30)
    assert bool(right.success) and float(right.cost) < 1e-12
    assert rotation_gap(right.transform[0], transform) < 1e-9
    assert translation_gap(right.transform[0], transform) < 1e-9

    swapped = dpnp(pixels.flip(-1)[None], points[None], weights, K, start, iterations=30)
    wrong = (not bool(swapped.success)) or (
        float(swapped.cost) > 1e3 and math.degrees(rotation_gap(swapped.transform[0], transform)) > 1.0
    )
    assert wrong


# ----------------------------------------------------------------------------------------------------------
# batching and dtypes


def test_batched_padded_samples_equal_solving_each_alone():
    counts = [30, 80, 12]
    samples = [scene(n, noise=1.0, outlier_fraction=0.2, seed=20 + i) for i, n in enumerate(counts)]
    starts = [perturbed(s[0], 4.0, 0.08, seed=20 + i) for i, s in enumerate(samples)]
    size = max(counts)

    def pad(t, fill):
        return torch.cat([t, torch.full((size - len(t), *t.shape[1:]), fill, dtype=F64)])

    pixels = torch.stack([pad(s[1], 0.0) for s in samples]).requires_grad_()
    points = torch.stack([pad(s[2], 0.0) for s in samples])
    weights = torch.stack([pad(s[3], 0.0) for s in samples])
    batched = dpnp(pixels, points, weights, K, torch.stack(starts), iterations=30, huber=3.0)
    (grad_batched,) = torch.autograd.grad(batched.transform.square().sum(), pixels)
    assert bool(batched.success.all())
    for i, (sample, start) in enumerate(zip(samples, starts)):
        alone_pixels = sample[1][None].clone().requires_grad_()
        alone = dpnp(alone_pixels, sample[2][None], sample[3][None], K, start[None], iterations=30, huber=3.0)
        (grad_alone,) = torch.autograd.grad(alone.transform.square().sum(), alone_pixels)
        assert torch.allclose(batched.transform[i].detach(), alone.transform[0].detach(), atol=1e-12)
        assert int(batched.iterations[i]) == int(alone.iterations[0])
        assert torch.allclose(grad_batched[i, : counts[i]], grad_alone[0], atol=1e-12)
        assert float(grad_batched[i, counts[i]:].abs().sum()) == 0.0


def test_float32_agrees_with_float64():
    """500 matches with outliers: float32 within 1e-5 rad / 1e-5 m of float64, pixel gradients within 1e-3
    relative."""
    transform, pixels, points, weights, _ = scene(500, noise=1.0, outlier_fraction=0.3, seed=1)
    start = perturbed(transform, 5.0, 0.10, seed=1)[None]
    results = {}
    for dtype in (torch.float64, torch.float32):
        leaf = pixels[None].to(dtype).requires_grad_()
        result = dpnp(leaf, points[None].to(dtype), weights[None].to(dtype), K.to(dtype), start.to(dtype),
                      iterations=30, huber=3.0)
        assert bool(result.success) and result.transform.dtype == dtype
        (grad,) = torch.autograd.grad(result.transform[:, :3, 3].sum(), leaf)
        results[dtype] = (result.transform.detach().double(), grad.double())
    (t64, g64), (t32, g32) = results[torch.float64], results[torch.float32]
    assert rotation_gap(t32, t64) < 1e-5 and translation_gap(t32, t64) < 1e-5
    assert float((g32 - g64).norm() / g64.norm()) < 1e-3


# ----------------------------------------------------------------------------------------------------------
# initializer


def test_ransac_initializer_then_dpnp():
    """RANSAC on the 200 highest weights (the outliers carry weight 0.05, so none of them) starts DPnP; a
    sample with three usable matches gets the fallback pose and success False."""
    transform, pixels, points, weights, outliers = scene(500, noise=1.0, outlier_fraction=0.5, seed=2)
    few = weights.clone()
    few[3:] = 0.0
    fallback = torch.eye(4, dtype=F64)[None].repeat(2, 1, 1)
    fallback[1, 2, 3] = 3.0
    start, ok = initial_pose_ransac(
        torch.stack([pixels, pixels]), torch.stack([points, points]), torch.stack([weights, few]), K, top=200,
        fallback=fallback,
    )
    assert ok.tolist() == [True, False]
    assert torch.equal(start[1], fallback[1])
    assert math.degrees(rotation_gap(start[0], transform)) < 2.0
    result = dpnp(pixels[None], points[None], weights[None], K, start[:1], iterations=20, huber=3.0)
    assert bool(result.success)
    assert math.degrees(rotation_gap(result.transform[0], transform)) < 0.1
    assert translation_gap(result.transform[0], transform) < 1e-2


def test_docstring_examples():
    outcome = doctest.testmod(dpnp_module)
    assert outcome.attempted >= 3 and outcome.failed == 0
