"""Differentiable densification (dmm_align/geometry/densify.py): the gradients to the pose and the points
(gradcheck in float64), a fronto-parallel plane's depth and coverage, empty regions, the soft z-test
(the nearest surface dominates), points behind the camera, per-sample independence in a batch, and the
Gaussian kernel.
"""

from __future__ import annotations

import pytest
import torch

from dmm_align.geometry.densify import densify_depth, gaussian_kernel
from dmm_align.geometry.se3 import make_transform, se3_exp, so3_exp

# a 64 x 48 camera, rendered at 16 x 12 (4 original pixels per output pixel)
K = torch.tensor([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
IMAGE = (48, 64)
OUT = (12, 16)


def _plane(z: float, x_range: tuple[float, float], y_range: tuple[float, float] = (-0.5, 0.5), n: int = 30,
           dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(n * n, 3) a fronto-parallel grid at depth z, whose x / y ranges are given at z = 2 (so the same
    ranges at another depth cover the same pixels)."""
    xs = torch.linspace(*x_range, n, dtype=dtype)
    ys = torch.linspace(*y_range, n, dtype=dtype)
    xy = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(-1, 2) * (z / 2.0)
    return torch.cat([xy, torch.full((xy.shape[0], 1), z, dtype=dtype)], 1)


def _dense(points: torch.Tensor, transform: torch.Tensor | None = None, **kwargs):
    transform = torch.eye(4, dtype=points.dtype)[None] if transform is None else transform
    return densify_depth(transform, points, torch.tensor([points.shape[0]]), K[None].to(points.dtype), IMAGE, OUT,
                         **kwargs)


# ----------------------------------------------------------------------------------------------------------
# 1. gradients


def test_gradcheck_to_the_pose_twist_and_the_points() -> None:
    """float64 gradcheck of depth and coverage w.r.t. an se(3) twist applied to each sample's pose and w.r.t.
    the points: two samples (35 + 25 points, a 1 m depth range so the soft z-test weighs them unequally),
    6 x 8 output."""
    generator = torch.Generator().manual_seed(0)
    dtype = torch.float64
    lengths = torch.tensor([35, 25])
    n = int(lengths.sum())
    z = 1.5 + torch.rand(n, generator=generator, dtype=dtype)
    u = 10 + 44 * torch.rand(n, generator=generator, dtype=dtype)
    v = 8 + 32 * torch.rand(n, generator=generator, dtype=dtype)
    cam = torch.stack([(u - 32) * z / 100, (v - 24) * z / 100, z], -1)
    # the base poses: small rigid motions; the points are expressed in the cloud frame
    base = torch.stack([
        make_transform(so3_exp(torch.tensor([0.02, -0.01, 0.03], dtype=dtype)), torch.tensor([0.01, 0.02, -0.01], dtype=dtype)),
        make_transform(so3_exp(torch.tensor([-0.03, 0.02, 0.01], dtype=dtype)), torch.tensor([-0.02, 0.0, 0.03], dtype=dtype)),
    ])
    batch_of = torch.repeat_interleave(torch.arange(2), lengths)
    rotation, translation = base[batch_of, :3, :3], base[batch_of, :3, 3]
    points = ((cam - translation)[:, None, :] @ rotation)[:, 0]  # R^T (cam - t)
    intrinsics = K.to(dtype).expand(2, 3, 3)
    twist = torch.zeros(2, 6, dtype=dtype, requires_grad=True)
    points = points.clone().requires_grad_(True)

    def render(twist: torch.Tensor, points: torch.Tensor):
        dense = densify_depth(se3_exp(twist) @ base, points, lengths, intrinsics, IMAGE, (6, 8), tau=0.2, sigma_px=1.0)
        return dense.depth, dense.coverage

    depth, coverage = render(twist, points)
    assert bool((depth > 0).all()) and bool((coverage > 0).all())  # every pixel near some point: smooth there
    assert torch.autograd.gradcheck(render, (twist, points), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_points_behind_the_camera_get_no_gradient() -> None:
    front = _plane(2.0, (-0.6, 0.6), n=8, dtype=torch.float64)
    behind = front * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    points = torch.cat([front, behind]).requires_grad_(True)
    dense = _dense(points)
    (dense.depth.sum() + dense.coverage.sum()).backward()
    assert float(points.grad[: len(front)].abs().sum()) > 0
    assert torch.equal(points.grad[len(front):], torch.zeros_like(behind))


# ----------------------------------------------------------------------------------------------------------
# 2. what the map shows


LEFT = (-0.6, -0.05)  # the left half of the image: output columns 0..7
RIGHT = (0.05, 0.6)  # the right half: output columns 8..15


def test_a_plane_gives_its_depth_and_coverage_and_empty_pixels_depth_zero() -> None:
    dense = _dense(_plane(2.0, LEFT))
    interior = (slice(None), slice(2, 10), slice(1, 6))
    assert bool(((dense.depth[interior] - 2.0).abs() < 1e-3).all())
    assert bool((dense.coverage[interior] > 0.5).all())
    assert bool((dense.coverage < 1).all() and (dense.coverage >= 0).all())
    empty = (slice(None), slice(None), slice(11, 16))  # beyond the kernel's reach of the last projected column
    assert bool((dense.depth[empty] == 0).all())
    assert bool((dense.coverage[empty] < 1e-3).all())


def test_soft_z_test_the_nearest_surface_dominates() -> None:
    """A second plane 1 m behind the first on the same pixels moves the depth by far less than a few cm
    (its weight is exp(-1 / tau) = e^-10 of the front one's); it only raises the coverage."""
    front = _plane(2.0, LEFT)
    alone = _dense(front)
    both = _dense(torch.cat([front, _plane(3.0, LEFT)]))
    interior = (slice(None), slice(2, 10), slice(1, 6))
    assert float((both.depth[interior] - alone.depth[interior]).abs().max()) < 0.02
    assert bool(((both.depth[interior] - 2.0).abs() < 0.02).all())
    assert bool((both.coverage[interior] >= alone.coverage[interior]).all())
    # the same back plane alone would read 3 m there: the change above is the soft z-test, not an average
    back = _dense(_plane(3.0, LEFT))
    assert bool(((back.depth[interior] - 3.0).abs() < 1e-3).all())


def test_points_behind_the_camera_are_ignored() -> None:
    """Points at negative depth (and at depth 0, and within min_depth) change neither depth nor coverage,
    including where their (unguarded) projection would land in the empty half."""
    front = _plane(2.0, LEFT)
    behind = _plane(2.0, RIGHT) * torch.tensor([1.0, 1.0, -1.0])
    on_plane = torch.tensor([[0.3, 0.0, 0.0], [0.2, 0.1, 5e-4]])
    alone = _dense(front)
    with_behind = _dense(torch.cat([behind[:400], front, behind[400:], on_plane]))
    assert torch.equal(with_behind.depth, alone.depth)
    assert torch.equal(with_behind.coverage, alone.coverage)


def test_samples_of_a_batch_are_independent() -> None:
    """Each sample's map is the one it gets alone, with its own pose and intrinsics; an empty sample is all 0."""
    first = _plane(2.0, LEFT)
    second = _plane(3.0, (-0.3, 0.4))
    pose_2 = make_transform(so3_exp(torch.tensor([0.0, 0.05, 0.0])), torch.tensor([0.1, 0.0, 0.2]))
    k_2 = torch.tensor([[80.0, 0, 30], [0, 80.0, 22], [0, 0, 1]])
    transforms = torch.stack([torch.eye(4), pose_2, torch.eye(4)])
    together = densify_depth(transforms, torch.cat([first, second]), torch.tensor([len(first), len(second), 0]),
                             torch.stack([K, k_2, K]), IMAGE, OUT)
    one = densify_depth(torch.eye(4)[None], first, torch.tensor([len(first)]), K[None], IMAGE, OUT)
    two = densify_depth(pose_2[None], second, torch.tensor([len(second)]), k_2[None], IMAGE, OUT)
    torch.testing.assert_close(together.depth[0], one.depth[0])
    torch.testing.assert_close(together.depth[1], two.depth[0])
    torch.testing.assert_close(together.coverage[:2], torch.cat([one.coverage, two.coverage]))
    assert bool((together.depth[2] == 0).all()) and bool((together.coverage[2] == 0).all())


@pytest.mark.parametrize("case", ["far_surface_on_other_pixels", "near_point_off_screen"])
def test_depth_of_a_surface_does_not_depend_on_points_elsewhere(case: str) -> None:
    """A plane keeps its depth whatever lies on other pixels: another plane 2.5 m nearer (left half), or one
    point 0.3 m from the camera that projects outside the image."""
    if case == "far_surface_on_other_pixels":
        plane, region, expected = _plane(4.5, RIGHT), (slice(None), slice(2, 10), slice(10, 15)), 4.5
        other = _plane(2.0, LEFT)
    else:
        plane, region, expected = _plane(2.0, (-0.6, 0.6)), (slice(None), slice(2, 10), slice(2, 14)), 2.0
        other = torch.tensor([[5.0, 0.0, 0.3]])  # u = 100 * 5 / 0.3 + 32: far outside the image
    reference = _dense(plane)
    assert bool(((reference.depth[region] - expected).abs() < 1e-2).all())  # alone, it is right
    dense = _dense(torch.cat([other, plane]))
    assert bool((dense.coverage[region] > 0.5).all())
    assert bool(((dense.depth[region] - expected).abs() < 1e-2).all())


def test_gaussian_kernel() -> None:
    for sigma, size in ((0.5, 3), (1.0, 5), (1.5, 7), (2.0, 9)):
        kernel = gaussian_kernel(sigma, torch.float64)
        assert kernel.shape == (1, 1, size, size) and kernel.dtype == torch.float64
        torch.testing.assert_close(kernel.sum(), torch.tensor(1.0, dtype=torch.float64))
        torch.testing.assert_close(kernel, kernel.flip(-1).flip(-2).transpose(-1, -2))
        assert int(kernel[0, 0].argmax()) == (size * size) // 2
