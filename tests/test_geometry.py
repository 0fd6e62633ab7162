"""Geometry core, tested the kornia way: smoke, batch shapes, round trips, float64 gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

from dmm_align.geometry import (
    apply_transform,
    backproject,
    compose,
    depth_to_points,
    geometric_state,
    inverse_transform,
    make_transform,
    pixel_grid,
    project,
    random_rigid_transform,
    rigidity_error,
    rotation_error_deg,
    sample_depth,
    scale_intrinsics,
    se3_exp,
    so3_exp,
    translation_error,
    weighted_procrustes,
    zbuffer,
    zbuffer_batch,
)

DTYPES = [torch.float32, torch.float64]


def tol(dtype: torch.dtype) -> dict[str, float]:
    return {"atol": 1e-4, "rtol": 1e-4} if dtype == torch.float32 else {"atol": 1e-9, "rtol": 1e-9}


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def intrinsics(dtype: torch.dtype = torch.float64, fx: float = 585.0, fy: float = 580.0) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, 320.0], [0.0, fy, 240.0], [0.0, 0.0, 1.0]], dtype=dtype)


def points_in_front(n: int, dtype: torch.dtype, seed: int = 0, batch: tuple[int, ...] = ()) -> torch.Tensor:
    g = gen(seed)
    xy = (torch.rand(*batch, n, 2, generator=g, dtype=torch.float64) - 0.5) * 2.0
    z = torch.rand(*batch, n, 1, generator=g, dtype=torch.float64) * 3.0 + 1.0
    return torch.cat([xy, z], -1).to(dtype)


def random_transforms(count: int, dtype: torch.dtype, seed: int = 0) -> torch.Tensor:
    g = gen(seed)
    return torch.stack([random_rigid_transform(math.pi, 0.5, generator=g, dtype=dtype) for _ in range(count)])


# ----------------------------------------------------------------------------------------------- SE(3)


@pytest.mark.parametrize("dtype", DTYPES)
class TestSE3:
    def test_make_transform_shapes(self, dtype):
        rotation = so3_exp(torch.randn(2, 5, 3, generator=gen(), dtype=torch.float64).to(dtype))
        transform = make_transform(rotation, torch.zeros(2, 5, 3, dtype=dtype))
        assert transform.shape == (2, 5, 4, 4) and transform.dtype == dtype
        assert torch.equal(transform[..., 3, :], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(2, 5, 4))

    def test_apply_transform_batched(self, dtype):
        transforms = random_transforms(3, dtype)
        points = points_in_front(7, dtype, batch=(3,))
        out = apply_transform(points, transforms)
        assert out.shape == (3, 7, 3)
        for b in range(3):
            expected = points[b] @ transforms[b, :3, :3].T + transforms[b, :3, 3]
            torch.testing.assert_close(out[b], expected, **tol(dtype))

    def test_inverse_round_trip(self, dtype):
        transforms = random_transforms(4, dtype)
        points = points_in_front(10, dtype, batch=(4,))
        back = apply_transform(apply_transform(points, transforms), inverse_transform(transforms))
        torch.testing.assert_close(back, points, **tol(dtype))
        eye = torch.eye(4, dtype=dtype).expand(4, 4, 4)
        torch.testing.assert_close(compose(transforms, inverse_transform(transforms)), eye, **tol(dtype))
        torch.testing.assert_close(compose(inverse_transform(transforms), transforms), eye, **tol(dtype))

    def test_compose_order(self, dtype):
        first, second = random_transforms(2, dtype)
        points = points_in_front(5, dtype)
        expected = apply_transform(apply_transform(points, second), first)
        torch.testing.assert_close(apply_transform(points, compose(first, second)), expected, **tol(dtype))

    @pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3, 1.0, 3.0])
    def test_so3_exp_orthonormal(self, dtype, scale):
        axis_angle = torch.randn(6, 3, generator=gen(1), dtype=torch.float64)
        axis_angle = (axis_angle / axis_angle.norm(dim=-1, keepdim=True) * scale).to(dtype)
        rotation = so3_exp(axis_angle)
        assert rotation.shape == (6, 3, 3)
        eye = torch.eye(3, dtype=dtype).expand(6, 3, 3)
        torch.testing.assert_close(rotation.transpose(-1, -2) @ rotation, eye, **tol(dtype))
        torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(6, dtype=dtype), **tol(dtype))
        assert torch.all(rigidity_error(make_transform(rotation, torch.zeros(6, 3, dtype=dtype))) < 1e-4)

    def test_so3_exp_angle_and_axis(self, dtype):
        axis = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
        rotation = so3_exp(axis * (math.pi / 2))
        expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)
        torch.testing.assert_close(rotation, expected, **tol(dtype))
        torch.testing.assert_close(so3_exp(torch.zeros(3, dtype=dtype)), torch.eye(3, dtype=dtype))
        axis_angle = torch.randn(5, 3, generator=gen(2), dtype=torch.float64).to(dtype)
        transforms = make_transform(so3_exp(axis_angle), torch.zeros(5, 3, dtype=dtype))
        angle = rotation_error_deg(transforms, torch.eye(4, dtype=dtype).expand(5, 4, 4))
        expected_angle = torch.rad2deg(axis_angle.norm(dim=-1))
        expected_angle = torch.where(expected_angle > 180, 360 - expected_angle, expected_angle)
        atol = 1e-2 if dtype == torch.float32 else 1e-6
        torch.testing.assert_close(angle, expected_angle, atol=atol, rtol=0)

    def test_se3_exp(self, dtype):
        twist = torch.randn(4, 6, generator=gen(3), dtype=torch.float64).to(dtype)
        transform = se3_exp(twist)
        assert transform.shape == (4, 4, 4)
        torch.testing.assert_close(transform[:, :3, 3], twist[:, 3:])
        torch.testing.assert_close(transform[:, :3, :3], so3_exp(twist[:, :3]))

    def test_errors(self, dtype):
        reference = random_transforms(1, dtype)[0]
        rotation = so3_exp(torch.tensor([0.0, 0.1, 0.0], dtype=dtype))
        offset = make_transform(rotation, torch.tensor([0.3, 0.0, 0.4], dtype=dtype))
        estimate = compose(reference, offset)
        assert float(rotation_error_deg(estimate, reference)) == pytest.approx(math.degrees(0.1), abs=1e-3)
        assert float(rotation_error_deg(reference, reference)) == pytest.approx(0.0, abs=0.05)
        moved = reference.clone()
        moved[:3, 3] += torch.tensor([0.3, 0.0, 0.4], dtype=dtype)
        assert float(translation_error(moved, reference)) == pytest.approx(0.5, abs=1e-5)

    def test_rigidity_error(self, dtype):
        transforms = random_transforms(3, dtype)
        assert torch.all(rigidity_error(transforms) < 1e-5)
        scaled = transforms.clone()
        scaled[0, :3, :3] *= 1.1
        bottom = transforms.clone()
        bottom[1, 3, 0] = 0.5
        nan = transforms.clone()
        nan[2, 0, 3] = float("nan")
        errors = rigidity_error(torch.stack([scaled[0], bottom[1], nan[2]]))
        assert errors[0] > 0.1 and errors[1] >= 0.5 and torch.isinf(errors[2])
        reflection = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=dtype))
        assert rigidity_error(reflection) >= 2.0 - 1e-6
        infinite = torch.eye(4, dtype=dtype)
        infinite[0, 0] = float("inf")
        assert torch.isinf(rigidity_error(infinite))

    def test_random_rigid_transform(self, dtype):
        g = gen(4)
        for _ in range(5):
            transform = random_rigid_transform(0.2, 0.1, generator=g, dtype=dtype)
            assert transform.shape == (4, 4) and transform.dtype == dtype
            assert rigidity_error(transform) < 1e-5
            assert float(rotation_error_deg(transform, torch.eye(4, dtype=dtype))) <= math.degrees(0.2) + 1e-3


# ---------------------------------------------------------------------------------------------- camera


@pytest.mark.parametrize("dtype", DTYPES)
class TestCamera:
    def test_project_known_value(self, dtype):
        K = intrinsics(dtype)
        pixels, depth = project(torch.tensor([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]], dtype=dtype), K)
        expected = torch.tensor([[320.0, 240.0], [320.0 + 292.5, 240.0 - 145.0]], dtype=dtype)
        torch.testing.assert_close(pixels, expected)
        torch.testing.assert_close(depth, torch.tensor([2.0, 2.0], dtype=dtype))

    def test_project_batched_shapes(self, dtype):
        K = intrinsics(dtype).expand(2, 3, 3)
        points = points_in_front(5, dtype, batch=(2,))
        pixels, depth = project(points, K)
        assert pixels.shape == (2, 5, 2) and depth.shape == (2, 5)
        single, _ = project(points[1], K[1])
        torch.testing.assert_close(pixels[1], single)
        broadcast, _ = project(points, intrinsics(dtype))
        torch.testing.assert_close(broadcast, pixels)

    def test_project_backproject_round_trip(self, dtype):
        K = torch.stack([intrinsics(dtype), intrinsics(dtype, fx=500.0, fy=510.0)])
        g = gen(5)
        size = torch.tensor([640.0, 480.0], dtype=torch.float64)
        pixels = (torch.rand(2, 20, 2, generator=g, dtype=torch.float64) * size).to(dtype)
        depth = (torch.rand(2, 20, generator=g, dtype=torch.float64) * 5 + 0.5).to(dtype)
        points = backproject(pixels, depth, K)
        assert points.shape == (2, 20, 3)
        reprojected, redepth = project(points, K)
        torch.testing.assert_close(reprojected, pixels, **tol(dtype))
        torch.testing.assert_close(redepth, depth)
        points2 = points_in_front(8, dtype, batch=(2,))
        pixels2, depth2 = project(points2, K)
        torch.testing.assert_close(backproject(pixels2, depth2, K), points2, **tol(dtype))

    def test_pixel_grid(self, dtype):
        grid = pixel_grid(2, 3, dtype=dtype)
        expected = torch.tensor([[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1]], dtype=dtype)
        torch.testing.assert_close(grid, expected)

    def test_sample_depth_nearest_and_outside(self, dtype):
        depth = torch.arange(12, dtype=dtype).reshape(3, 4)
        pixels = torch.tensor(
            [[0.0, 0.0], [3.0, 2.0], [1.4, 0.6], [-1.0, 0.0], [4.0, 0.0], [0.0, 3.0]], dtype=dtype
        )
        expected = torch.tensor([0.0, 11.0, 5.0, 0.0, 0.0, 0.0], dtype=dtype)
        torch.testing.assert_close(sample_depth(depth, pixels), expected)

    def test_depth_to_points_round_trip(self, dtype):
        K = torch.tensor([[50.0, 0.0, 7.5], [0.0, 55.0, 5.5], [0.0, 0.0, 1.0]], dtype=dtype)
        depth = (torch.rand(12, 16, generator=gen(6), dtype=torch.float64) * 4 + 0.5).to(dtype)
        depth[0, :4] = 0.0
        depth[5, 5] = 9.0
        points, pixels = depth_to_points(depth, K, max_depth=6.0)
        assert points.shape == (12 * 16 - 5, 3) and pixels.shape == (12 * 16 - 5, 2)
        reprojected, z = project(points, K)
        torch.testing.assert_close(reprojected, pixels, **tol(dtype))
        torch.testing.assert_close(z, sample_depth(depth, pixels))
        all_points, _ = depth_to_points(depth, K)
        assert all_points.shape[0] == 12 * 16 - 4

    def test_zbuffer_keeps_nearest(self, dtype):
        K = torch.tensor([[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]], dtype=dtype)
        points = torch.tensor(
            [[0.0, 0.0, 3.0], [0.0, 0.0, 1.5], [0.2, 0.0, 2.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]],
            dtype=dtype,
        )
        depth = zbuffer(points, K, 6, 8)
        assert depth.shape == (6, 8)
        assert float(depth[3, 4]) == pytest.approx(1.5)
        assert float(depth[3, 5]) == pytest.approx(2.0)
        assert int((depth > 0).sum()) == 2  # behind-camera and out-of-image points land nowhere

    def test_scale_intrinsics_matches_resize(self, dtype):
        K = intrinsics(dtype)
        points = points_in_front(30, dtype)
        pixels, _ = project(points, K)
        for sx, sy in [(0.5, 0.5), (0.4, 0.5), (2.0, 1.5)]:
            scaled_pixels, _ = project(points, scale_intrinsics(K, sx, sy))
            expected = torch.stack([(pixels[:, 0] + 0.5) * sx - 0.5, (pixels[:, 1] + 0.5) * sy - 0.5], -1)
            torch.testing.assert_close(scaled_pixels, expected, **tol(dtype))
        batched = scale_intrinsics(K.expand(3, 3, 3), 0.5, 0.5)
        assert batched.shape == (3, 3, 3)
        # Pixel-centre convention: the full image [-0.5, W - 0.5] maps onto [-0.5, W * s - 0.5].
        corner = torch.tensor([[-0.5, -0.5], [639.5, 479.5]], dtype=dtype)
        rays = backproject(corner, torch.ones(2, dtype=dtype), K)
        mapped, _ = project(rays, scale_intrinsics(K, 0.05, 0.05))
        expected_corners = torch.tensor([[-0.5, -0.5], [31.5, 23.5]], dtype=dtype)
        torch.testing.assert_close(mapped, expected_corners, **tol(dtype))


# ------------------------------------------------------------------------------------------- alignment


@pytest.mark.parametrize("dtype", DTYPES)
class TestProcrustes:
    def test_recovers_transform(self, dtype):
        transforms = random_transforms(3, dtype, seed=7)
        src = points_in_front(20, dtype, seed=8, batch=(3,))
        ref = apply_transform(src, transforms)
        estimate = weighted_procrustes(src, ref)
        assert estimate.shape == (3, 4, 4)
        atol = 1e-4 if dtype == torch.float32 else 1e-9
        torch.testing.assert_close(estimate, transforms, atol=atol, rtol=0)

    def test_weights_zero_out_outliers(self, dtype):
        transform = random_transforms(1, dtype, seed=9)[0]
        src = points_in_front(30, dtype, seed=10)
        ref = apply_transform(src, transform)
        ref[:10] += torch.randn(10, 3, generator=gen(11), dtype=torch.float64).to(dtype)
        weights = torch.ones(30, dtype=dtype)
        weights[:10] = 0.0
        estimate = weighted_procrustes(src, ref, weights)
        torch.testing.assert_close(estimate, transform, atol=1e-4 if dtype == torch.float32 else 1e-9, rtol=0)
        unweighted = weighted_procrustes(src, ref)
        assert float(translation_error(unweighted, transform)) > 1e-3

    def test_no_reflection(self, dtype):
        src = points_in_front(10, dtype, seed=12)
        ref = src * torch.tensor([1.0, 1.0, -1.0], dtype=dtype)  # a mirror image: best proper rotation
        estimate = weighted_procrustes(src, ref)
        assert float(torch.linalg.det(estimate[:3, :3])) == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------------------------------- geometric state

SMALL_K = [[10.0, 0.0, 4.0], [0.0, 10.0, 3.0], [0.0, 0.0, 1.0]]  # a 6 x 8 image, principal point (4, 3)


def _on_ray(x: float, y: float, z: float, dtype: torch.dtype) -> torch.Tensor:
    """(3,) the camera-frame point at depth z that projects to pixel (x, y) under SMALL_K."""
    K = torch.tensor(SMALL_K, dtype=dtype)
    return backproject(torch.tensor([[x, y]], dtype=dtype), torch.tensor([z], dtype=dtype), K)[0]


@pytest.mark.parametrize("dtype", DTYPES)
def test_zbuffer_batch_matches_per_sample(dtype):
    K = torch.tensor(SMALL_K, dtype=dtype).repeat(3, 1, 1)
    K[1] = torch.tensor([[8.0, 0.0, 3.5], [0.0, 9.0, 2.5], [0.0, 0.0, 1.0]], dtype=dtype)
    scale = torch.tensor([0.5, 0.4, 1.0], dtype=dtype)
    behind = torch.tensor([[0.0, 0.0, -1.0]], dtype=dtype)
    first = torch.cat([points_in_front(40, dtype, seed=40) * scale, behind])
    second = points_in_front(40, dtype, seed=41) * scale
    # Pixel (x=2, y=1) in both samples: 0.9 m in the first, 0.8 m and 0.5 m in the second (the random
    # points lie at z >= 1 m, so these are the nearest there).
    first = torch.cat([first, _on_ray(2.0, 1.0, 0.9, dtype)[None]])
    rays = torch.tensor([[2.0, 1.0], [2.0, 1.0]], dtype=dtype)
    second = torch.cat([second, backproject(rays, torch.tensor([0.8, 0.5], dtype=dtype), K[1])])
    points = torch.cat([first, second])
    index = torch.cat([torch.zeros(len(first), dtype=torch.long), torch.ones(len(second), dtype=torch.long)])
    order = torch.randperm(len(points), generator=gen(42))  # packing order does not matter
    depth = zbuffer_batch(points[order].requires_grad_(), index[order], K, 3, 6, 8)
    assert depth.shape == (3, 6, 8) and depth.dtype == dtype and not depth.requires_grad
    assert torch.equal(depth[0], zbuffer(first, K[0], 6, 8))
    assert torch.equal(depth[1], zbuffer(second, K[1], 6, 8))
    assert torch.equal(depth[2], torch.zeros(6, 8, dtype=dtype))  # the third sample has no points
    assert float(depth[0, 1, 2]) == pytest.approx(0.9)
    assert float(depth[1, 1, 2]) == pytest.approx(0.5)
    assert int((depth[0] > 0).sum()) > 5 and int((depth[1] > 0).sum()) > 5


@pytest.mark.parametrize("dtype", DTYPES)
def test_geometric_state_depth_order_and_visibility(dtype):
    """A wall at z = 2 m in front of a point at 3 m on the same ray, seen under a non-trivial pose."""
    wall = [_on_ray(float(x), float(y), 2.0, dtype) for y in range(2, 5) for x in range(2, 6)]
    hidden = _on_ray(4.0, 3.0, 3.0, dtype)  # behind the wall pixel (4, 3)
    slightly = _on_ray(5.0, 4.0, 2.04, dtype)  # 4 cm behind the wall pixel (5, 4): within the tolerance
    too_far = _on_ray(5.0, 4.0, 2.06, dtype)  # 6 cm behind it: occluded
    behind_camera = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
    outside = _on_ray(20.0, 3.0, 2.0, dtype)
    corner = _on_ray(0.0, 0.0, 2.0, dtype)  # pixel (0, 0): where a clamped, unmasked look-up reads
    off_cloud = _on_ray(7.0, 0.0, 5.0, dtype)  # not in the cloud; no cloud point lands on pixel (7, 0)
    cloud_cam = torch.stack([*wall, hidden, slightly, too_far, behind_camera, outside, corner])
    transform = random_transforms(1, dtype, seed=43)
    cloud = apply_transform(cloud_cam, inverse_transform(transform[0]))
    on_wall, wall_22 = wall[6], wall[0]  # pixels (4, 3) and (2, 2)
    rows = [
        ((4.0, 3.0), [on_wall, hidden]),
        ((2.0, 2.0), [outside, behind_camera]),
        ((-3.0, 1.0), [hidden, wall_22]),  # u_i outside the image
        ((5.0, 4.0), [slightly, too_far]),
        ((7.0, 0.0), [off_cloud, on_wall]),  # u_i on a pixel no point lands on
    ]
    candidates_cam = torch.stack([torch.stack(points) for _, points in rows])[None]
    candidates = apply_transform(candidates_cam.reshape(1, -1, 3), inverse_transform(transform))
    candidates = candidates.reshape(1, 5, 2, 3)
    pixels = torch.tensor([[pixel for pixel, _ in rows]], dtype=dtype)
    K = torch.tensor(SMALL_K, dtype=dtype)[None]
    lengths, pair_batch = torch.tensor([len(cloud)]), torch.zeros(1, dtype=torch.long)
    dustbin = torch.zeros(1, 5, dtype=dtype)
    state = geometric_state(transform, cloud, lengths, K, (6, 8), candidates, pixels, pair_batch, dustbin)
    expected_depth = torch.zeros(1, 6, 8, dtype=dtype)
    expected_depth[0, 2:5, 2:6] = 2.0  # the wall hides every point behind it
    expected_depth[0, 0, 0] = 2.0
    torch.testing.assert_close(state.depth, expected_depth, **tol(dtype))
    assert torch.equal(state.visibility, expected_depth > 0)
    assert state.residual.shape == state.point_depth.shape == state.front_gap.shape == (1, 5, 2)
    assert state.visible.shape == (1, 5, 2) and state.visible.dtype == torch.bool
    expected_point_depth = torch.tensor(
        [[[2.0, 3.0], [2.0, -1.0], [3.0, 2.0], [2.04, 2.06], [5.0, 2.0]]], dtype=dtype
    )
    torch.testing.assert_close(state.point_depth, expected_point_depth, **tol(dtype))
    expected_gap = torch.tensor(
        [[[0.0, 1.0], [0.0, -3.0], [0.0, 0.0], [0.04, 0.06], [0.0, 0.0]]], dtype=dtype
    )
    torch.testing.assert_close(state.front_gap, expected_gap, **tol(dtype))
    expected_visible = torch.tensor(
        [[[True, False], [False, False], [False, True], [True, False], [True, True]]]
    )
    assert torch.equal(state.visible, expected_visible)
    # Residuals: the pixel distance from each candidate's projection to u_i (behind the camera: any value).
    distance = [
        [0.0, 0.0],
        [math.hypot(18, 1), 0.0],
        [math.hypot(7, 2), math.hypot(5, 1)],
        [0.0, 0.0],
        [0.0, math.hypot(3, 3)],
    ]
    mask = torch.ones(1, 5, 2, dtype=torch.bool)
    mask[0, 1, 1] = False
    atol = 1e-3 if dtype == torch.float32 else 1e-9
    torch.testing.assert_close(
        state.residual[mask], torch.tensor([distance], dtype=dtype)[mask], atol=atol, rtol=0
    )
    assert torch.isfinite(state.residual).all()


def _pair_scene(dtype: torch.dtype, noise: float = 0.0):
    """Two samples with their own pose and camera; P = 3 patch pairs of m = 4 rows and k = 3 candidates.

    Row pixels are GT projections of cloud points; candidate 0 is that point, candidates 1 and 2 are other
    points of the same sample. Returns the inputs of ``geometric_state`` and the camera-frame candidates.
    """
    K = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]], dtype=dtype).repeat(2, 1, 1)
    K[1] = torch.tensor([[36.0, 0.0, 16.0], [0.0, 38.0, 11.0], [0.0, 0.0, 1.0]], dtype=dtype)
    transforms = random_transforms(2, dtype, seed=13)
    scale = torch.tensor([0.3, 0.3, 1.0], dtype=dtype)
    cams = [points_in_front(40, dtype, seed=20 + b) * scale for b in range(2)]
    clouds = [apply_transform(cam, inverse_transform(transforms[b])) for b, cam in enumerate(cams)]
    pair_batch = torch.tensor([1, 0, 1])
    chosen = torch.randperm(40, generator=gen(44))[: 3 * 4 * 3].reshape(3, 4, 3)  # distinct points
    candidates = torch.stack([clouds[b][chosen[p]] for p, b in enumerate(pair_batch.tolist())])
    candidates_cam = torch.stack([cams[b][chosen[p]] for p, b in enumerate(pair_batch.tolist())])
    pixels = torch.stack(
        [project(candidates_cam[p, :, 0], K[b])[0] for p, b in enumerate(pair_batch.tolist())]
    )
    if noise:
        pixels = pixels + noise * torch.randn(pixels.shape, generator=gen(14), dtype=torch.float64).to(dtype)
    dustbin = torch.rand(3, 4, generator=gen(45), dtype=torch.float64).to(dtype)
    lengths = torch.tensor([40, 40])
    inputs = (transforms, torch.cat(clouds), lengths, K, (24, 32), candidates, pixels, pair_batch, dustbin)
    return inputs, candidates_cam, cams


@pytest.mark.parametrize("dtype", DTYPES)
def test_geometric_state_gt_residual(dtype):
    inputs, candidates_cam, cams = _pair_scene(dtype)
    transforms, _, _, K, _, _, pixels, pair_batch, _ = inputs
    state = geometric_state(*inputs)
    assert state.depth.shape == (2, 24, 32) and torch.equal(state.visibility, state.depth > 0)
    assert state.residual.shape == state.point_depth.shape == state.front_gap.shape == (3, 4, 3)
    assert state.confidence.shape == (3, 4)
    for b in range(2):
        torch.testing.assert_close(state.depth[b], zbuffer(cams[b], K[b], 24, 32), **tol(dtype))
    atol = 1e-3 if dtype == torch.float32 else 1e-9
    # The correct candidate projects onto its pixel; a wrong one lies at the known pixel distance.
    torch.testing.assert_close(state.residual[..., 0], torch.zeros(3, 4, dtype=dtype), atol=atol, rtol=0)
    known = project(candidates_cam.reshape(3, 12, 3), K[pair_batch])[0].reshape(3, 4, 3, 2)
    distance = torch.linalg.norm(known - pixels[:, :, None], dim=-1)
    assert torch.all(distance[..., 1:] > 0.5)
    torch.testing.assert_close(state.residual, distance, atol=atol, rtol=1e-4)
    torch.testing.assert_close(state.point_depth, candidates_cam[..., 2], **tol(dtype))
    assert torch.all(state.front_gap[..., 0] >= -1e-5)  # a pixel's z-buffer is never behind its point
    shifted = transforms.clone()
    shifted[:, 0, 3] += 0.1
    moved = geometric_state(shifted, *inputs[1:])
    assert torch.all(moved.residual[..., 0] > 0.5)


@pytest.mark.parametrize("dtype", DTYPES)
def test_geometric_state_pair_batch_selects_pose(dtype):
    inputs, _, _ = _pair_scene(dtype)
    transforms, clouds, lengths, K, size, candidates, pixels, pair_batch, dustbin = inputs
    assert float(translation_error(transforms[0], transforms[1])) > 0.1
    state = geometric_state(*inputs)
    for p, b in enumerate(pair_batch.tolist()):
        one, pair = slice(b, b + 1), slice(p, p + 1)
        cloud, only_pair = clouds[40 * b : 40 * (b + 1)], torch.zeros(1, dtype=torch.long)
        sample = (transforms[one], cloud, lengths[one], K[one], size)
        alone = geometric_state(*sample, candidates[pair], pixels[pair], only_pair, dustbin[pair])
        torch.testing.assert_close(state.depth[b : b + 1], alone.depth)
        torch.testing.assert_close(state.residual[p : p + 1], alone.residual)
        torch.testing.assert_close(state.point_depth[p : p + 1], alone.point_depth)
        torch.testing.assert_close(state.front_gap[p : p + 1], alone.front_gap)
        assert torch.equal(state.visible[p : p + 1], alone.visible)
    swapped = geometric_state(*inputs[:7], 1 - pair_batch, dustbin)  # each pair under the other pose
    assert torch.all(swapped.residual[..., 0] > 1.0)


def test_geometric_state_confidence():
    inputs, _, _ = _pair_scene(torch.float64)
    dustbin = inputs[-1].clone().requires_grad_()
    state = geometric_state(*inputs[:-1], dustbin)
    assert state.confidence.shape == (3, 4)
    torch.testing.assert_close(state.confidence, 1.0 - dustbin, atol=0, rtol=0)
    state.confidence.sum().backward()
    torch.testing.assert_close(dustbin.grad, -torch.ones(3, 4, dtype=torch.float64))
    empty = geometric_state(*inputs[:-1], torch.ones(3, 4, dtype=torch.float64))
    assert torch.equal(empty.confidence, torch.zeros(3, 4, dtype=torch.float64))


# ---------------------------------------------------------------------------------------------- gradcheck


def _double(*shape: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(*shape, generator=gen(seed), dtype=torch.float64)


def test_gradcheck_project():
    points = points_in_front(4, torch.float64, seed=30, batch=(2,)).requires_grad_()
    K = intrinsics().expand(2, 3, 3).clone()
    K[1, 0, 1] = 2.0  # skew path
    K.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, k: project(p, k), (points, K))


def test_gradcheck_backproject():
    pixels = (torch.rand(2, 5, 2, generator=gen(31), dtype=torch.float64) * 400).requires_grad_()
    depth = (torch.rand(2, 5, generator=gen(32), dtype=torch.float64) + 1).requires_grad_()
    K = intrinsics().expand(2, 3, 3).clone().requires_grad_()
    assert torch.autograd.gradcheck(backproject, (pixels, depth, K))


def test_gradcheck_apply_transform():
    points = _double(2, 5, 3, seed=33).requires_grad_()
    transforms = random_transforms(2, torch.float64, seed=34).requires_grad_()
    assert torch.autograd.gradcheck(apply_transform, (points, transforms))


@pytest.mark.parametrize("scale", [0.0, 1e-5, 0.5, 2.5])
def test_gradcheck_so3_exp(scale):
    axis_angle = _double(3, 3, seed=35)
    axis_angle = (axis_angle / axis_angle.norm(dim=-1, keepdim=True) * scale).requires_grad_()
    assert torch.autograd.gradcheck(so3_exp, (axis_angle,))


def test_so3_exp_gradient_finite_at_zero():
    axis_angle = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    so3_exp(axis_angle).sum().backward()
    assert torch.isfinite(axis_angle.grad).all()


def test_gradcheck_weighted_procrustes():
    transform = random_transforms(1, torch.float64, seed=36)[0]
    src = points_in_front(8, torch.float64, seed=37)
    ref = apply_transform(src, transform) + 0.01 * _double(8, 3, seed=38)
    weights = torch.rand(8, generator=gen(39), dtype=torch.float64) + 0.5
    assert torch.autograd.gradcheck(
        weighted_procrustes, (src.requires_grad_(), ref.requires_grad_(), weights.requires_grad_())
    )


def test_gradcheck_geometric_state_wrt_twist():
    inputs, _, _ = _pair_scene(torch.float64, noise=0.5)  # pixel noise keeps every residual away from 0
    transforms = inputs[0]

    def cues(twist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        state = geometric_state(se3_exp(twist) @ transforms, *inputs[1:])
        return state.residual, state.point_depth

    twist = (1e-2 * _double(2, 6, seed=46)).requires_grad_()
    assert all(cue.requires_grad for cue in cues(twist))  # gradcheck skips outputs without a graph
    assert torch.autograd.gradcheck(cues, (twist,))


def test_gradcheck_geometric_state_wrt_candidates():
    inputs, _, _ = _pair_scene(torch.float64, noise=0.5)
    transforms, clouds, lengths, K, size, candidates, pixels, pair_batch, dustbin = inputs

    def cues(points: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        state = geometric_state(transforms, clouds, lengths, K, size, points, rows, pair_batch, dustbin)
        return state.residual, state.point_depth, state.front_gap

    points, rows = candidates.clone().requires_grad_(), pixels.clone().requires_grad_()
    assert all(cue.requires_grad for cue in cues(points, rows))  # gradcheck skips outputs without a graph
    assert torch.autograd.gradcheck(cues, (points, rows))
