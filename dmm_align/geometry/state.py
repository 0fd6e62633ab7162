"""The pose-induced geometric state that closes the loop."""

from __future__ import annotations

import torch
from torch import Tensor

from dmm_align.geometry.camera import project, zbuffer
from dmm_align.geometry.se3 import apply_transform
from dmm_align.types import Correspondences, GeometricState

__all__ = ["geometric_state_from_pose"]


def geometric_state_from_pose(
    transform: Tensor,
    pcd_points: Tensor,
    lengths: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    correspondences: Correspondences,
) -> GeometricState:
    """Renders what a pose implies: projected depth, visibility, and per-correspondence residuals.

    Args:
        transform: (B, 4, 4) cloud-to-image poses.
        pcd_points: (sum N_b, 3) packed clouds.
        lengths: (B,) points per sample.
        intrinsics: (B, 3, 3) at the original resolution.
        image_size: (H, W) of the original image.
        correspondences: K correspondences of the batch.

    Returns:
        The state; ``residual`` is differentiable in ``transform`` and the correspondence coordinates.
    """
    height, width = image_size
    offsets = torch.cat([lengths.new_zeros(1), torch.cumsum(lengths, 0)])
    depths, visibilities = [], []
    for b in range(transform.shape[0]):
        points_cam = apply_transform(pcd_points[offsets[b] : offsets[b + 1]], transform[b])
        depth = zbuffer(points_cam.detach(), intrinsics[b], height, width)
        depths.append(depth)
        visibilities.append(depth > 0)
    depth_maps = torch.stack(depths)

    index = correspondences.batch_index
    corr_cam = apply_transform(correspondences.points[:, None, :], transform[index])[:, 0]
    pixels, point_depth = project(corr_cam[:, None, :], intrinsics[index])
    pixels = pixels[:, 0]
    point_depth = point_depth[:, 0]
    residual = torch.linalg.norm(pixels - correspondences.pixels, dim=-1)

    cols = torch.round(correspondences.pixels[:, 0]).long()
    rows = torch.round(correspondences.pixels[:, 1]).long()
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    front = depth_maps[index, rows.clamp(0, height - 1), cols.clamp(0, width - 1)]
    front = torch.where(inside, front, torch.zeros_like(front))
    front_gap = torch.where(front > 0, point_depth - front, torch.zeros_like(point_depth))
    return GeometricState(
        transform=transform,
        depth=depth_maps,
        visibility=torch.stack(visibilities),
        residual=residual,
        point_depth=point_depth,
        front_gap=front_gap,
    )
