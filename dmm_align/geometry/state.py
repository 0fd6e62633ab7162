"""The pose-induced geometric state that closes the loop.

A pose ``T`` (cloud to camera) turns the local assignment's candidates into checkable geometry. The whole
cloud, moved by ``T`` and projected with ``K``, gives a z-buffer per image: the depth of the nearest point
per pixel (0 where none lands) and its footprint, the visibility mask. Each candidate entry (pixel
``u_i``, candidate point ``x_j``) then gets four cues: the reprojection residual ``|pi(K T x_j) - u_i|`` in
pixels (does the match agree with the pose?), the camera depth of ``T x_j``, the front gap, its depth minus
the z-buffer depth at ``u_i`` (~0 on the front surface the pixel sees, > 0 behind it, i.e. occluded there),
and whether ``x_j`` is visible at all: in front of the camera, projected inside the image and not hidden
behind the front surface at its own projection. The residual, the depth and the front gap are
differentiable in the pose and the candidates; the z-buffer and the visibility tests are not. Each row's
confidence is its assignment mass off the dustbin.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dmm_align.geometry.camera import project
from dmm_align.geometry.se3 import apply_transform
from dmm_align.types import GeometricState

__all__ = ["zbuffer_batch", "geometric_state"]


def _pixel_index(pixels: Tensor, height: int, width: int) -> tuple[Tensor, Tensor, Tensor]:
    """Nearest pixel of (x, y) coordinates, as :func:`~dmm_align.geometry.camera.zbuffer` rounds them.

    Args:
        pixels: (*, 2) pixel coordinates (x, y); not differentiated.
        height, width: image size.

    Returns:
        rows: (*,) long row index, clamped into the image.
        cols: (*,) long column index, clamped into the image.
        inside: (*,) bool, the rounded pixel lies inside the image (False for non-finite coordinates).
    """
    cols = torch.round(pixels[..., 0].detach())
    rows = torch.round(pixels[..., 1].detach())
    # Test before the cast to long: huge or non-finite coordinates would wrap around.
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    cols = torch.where(inside, cols, torch.zeros_like(cols)).long()
    rows = torch.where(inside, rows, torch.zeros_like(rows)).long()
    return rows, cols, inside


def zbuffer_batch(
    points_cam: Tensor,
    batch_index: Tensor,
    intrinsics: Tensor,
    batch_size: int,
    height: int,
    width: int,
    min_depth: float = 1e-3,
) -> Tensor:
    """Renders the nearest depth per pixel of the projected clouds of a whole batch at once.

    Pixels are rounded as in :func:`~dmm_align.geometry.camera.zbuffer` (x to column, y to row); one
    ``scatter_reduce(amin)`` over the flat (sample, row, column) index renders every sample. Not
    differentiable.

    Args:
        points_cam: (N, 3) packed camera-frame points of all samples.
        batch_index: (N,) long, the sample of each point.
        intrinsics: (B, 3, 3) camera matrices.
        batch_size: B.
        height, width: image size.
        min_depth: points closer than this (or behind the camera) are ignored.

    Returns:
        (B, H, W) depth maps; pixels that no point hits are 0.
    """
    with torch.no_grad():
        pixels, depth = project(points_cam.detach()[:, None, :], intrinsics.detach()[batch_index])
        pixels, depth = pixels[:, 0], depth[:, 0]
        rows, cols, inside = _pixel_index(pixels, height, width)
        keep = inside & (depth > min_depth)
        flat = (batch_index[keep] * height + rows[keep]) * width + cols[keep]
        buffer = torch.full(
            (batch_size * height * width,), float("inf"), dtype=points_cam.dtype, device=points_cam.device
        )
        buffer = buffer.scatter_reduce(0, flat, depth[keep], reduce="amin", include_self=True)
        buffer = torch.where(torch.isinf(buffer), torch.zeros_like(buffer), buffer)
    return buffer.reshape(batch_size, height, width)


def geometric_state(
    transform: Tensor,
    pcd_points: Tensor,
    lengths: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    candidate_points: Tensor,
    candidate_pixels: Tensor,
    pair_batch: Tensor,
    dustbin: Tensor,
    front_tolerance: float = 0.05,
    min_depth: float = 1e-3,
) -> GeometricState:
    """Renders what a pose implies for the candidates of a local assignment.

    Args:
        transform: (B, 4, 4) cloud-to-camera poses.
        pcd_points: (sum N_b, 3) packed clouds, each in its cloud frame.
        lengths: (B,) points per sample.
        intrinsics: (B, 3, 3) at the original resolution.
        image_size: (H, W) of the original image.
        candidate_points: (P, m, k, 3) per patch pair p and each of its m pixels, the k candidate points in
            the cloud frame.
        candidate_pixels: (P, m, 2) pixel (x, y) of each row, original resolution.
        pair_batch: (P,) long, the sample of each patch pair.
        dustbin: (P, m) each row's dustbin mass in [0, 1].
        front_tolerance: how far (metres) a candidate may lie behind the z-buffer depth at its own
            projection and still count as visible.
        min_depth: camera depth below which points are behind the camera (z-buffer and visibility).

    Returns:
        The state: ``depth`` / ``visibility`` (B, H, W), ``residual`` / ``point_depth`` / ``front_gap`` /
        ``visible`` (P, m, k), ``confidence`` (P, m). ``residual``, ``point_depth`` and ``front_gap`` are
        differentiable in ``transform``, ``candidate_points`` and (``residual``) ``candidate_pixels``.
        A candidate whose own projection hits a pixel no cloud point lands on is not occluded there, so
        it counts as visible when it is in front of the camera and inside the image.
    """
    height, width = image_size
    batch_size = transform.shape[0]
    point_batch = torch.repeat_interleave(torch.arange(batch_size, device=lengths.device), lengths)
    point_batch = point_batch.to(pcd_points.device)
    with torch.no_grad():
        cloud_cam = apply_transform(pcd_points.detach()[:, None, :], transform.detach()[point_batch])[:, 0]
    depth = zbuffer_batch(cloud_cam, point_batch, intrinsics, batch_size, height, width, min_depth)

    count, rows_per_pair, k = candidate_points.shape[:3]
    candidates_cam = apply_transform(
        candidate_points.reshape(count, rows_per_pair * k, 3), transform[pair_batch]
    )
    projected, point_depth = project(candidates_cam, intrinsics[pair_batch])
    projected = projected.reshape(count, rows_per_pair, k, 2)
    point_depth = point_depth.reshape(count, rows_per_pair, k)
    residual = torch.linalg.norm(projected - candidate_pixels[:, :, None, :], dim=-1)

    # Depth of the surface each row's pixel u_i sees, broadcast over its k candidates.
    rows, cols, inside = _pixel_index(candidate_pixels, height, width)
    front = depth[pair_batch[:, None], rows, cols]
    seen = inside & (front > 0)
    front_gap = torch.where(seen[..., None], point_depth - front[..., None], torch.zeros_like(point_depth))

    # Each candidate against the surface at its own projection.
    own_rows, own_cols, own_inside = _pixel_index(projected, height, width)
    own_front = depth[pair_batch[:, None, None], own_rows, own_cols]
    own_depth = point_depth.detach()
    occluded = (own_front > 0) & (own_depth > own_front + front_tolerance)
    visible = (own_depth > min_depth) & own_inside & ~occluded

    return GeometricState(
        transform=transform,
        depth=depth,
        visibility=depth > 0,
        residual=residual,
        point_depth=point_depth,
        front_gap=front_gap,
        visible=visible,
        confidence=1.0 - dustbin,
    )
