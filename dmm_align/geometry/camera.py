"""Pinhole projection, back-projection, depth maps and z-buffers.

Pixel coordinates are ``(x, y) = (column, row)`` of pixel centres, as OpenCV uses them.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "project",
    "backproject",
    "depth_to_points",
    "pixel_grid",
    "sample_depth",
    "zbuffer",
    "scale_intrinsics",
]


def project(points_cam: Tensor, intrinsics: Tensor, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """Projects camera-frame points to pixels.

    Args:
        points_cam: (*, N, 3) points in camera coordinates.
        intrinsics: (*, 3, 3) camera matrices.
        eps: lower bound on |z| in the division.

    Returns:
        pixels: (*, N, 2) pixel coordinates (x, y).
        depth: (*, N) z coordinates (negative behind the camera).
    """
    depth = points_cam[..., 2]
    safe = torch.where(depth.abs() < eps, torch.full_like(depth, eps), depth)
    normalized = points_cam[..., :2] / safe[..., None]
    focal = torch.stack([intrinsics[..., 0, 0], intrinsics[..., 1, 1]], dim=-1)[..., None, :]
    center = intrinsics[..., None, :2, 2]
    skew = intrinsics[..., 0, 1][..., None]
    pixels = normalized * focal + center
    pixels = torch.stack([pixels[..., 0] + skew * normalized[..., 1], pixels[..., 1]], dim=-1)
    return pixels, depth


def backproject(pixels: Tensor, depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Lifts pixels with depth to camera-frame points (zero skew).

    Args:
        pixels: (*, N, 2) pixel coordinates (x, y).
        depth: (*, N) depth along the optical axis.
        intrinsics: (*, 3, 3).

    Returns:
        (*, N, 3) points.
    """
    fx = intrinsics[..., 0, 0][..., None]
    fy = intrinsics[..., 1, 1][..., None]
    cx = intrinsics[..., 0, 2][..., None]
    cy = intrinsics[..., 1, 2][..., None]
    x = (pixels[..., 0] - cx) / fx * depth
    y = (pixels[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def pixel_grid(height: int, width: int, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """(H * W, 2) pixel coordinates (x, y) in row-major order."""
    rows, cols = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1)


def depth_to_points(
    depth: Tensor, intrinsics: Tensor, min_depth: float = 1e-6, max_depth: float = float("inf")
) -> tuple[Tensor, Tensor]:
    """Lifts the valid pixels of one depth map to points.

    Args:
        depth: (H, W) depth in metres; values outside (min_depth, max_depth] are invalid.
        intrinsics: (3, 3).

    Returns:
        points: (N, 3) camera-frame points of the valid pixels.
        pixels: (N, 2) their pixel coordinates (x, y).
    """
    height, width = depth.shape
    pixels = pixel_grid(height, width, device=depth.device, dtype=depth.dtype)
    values = depth.reshape(-1)
    valid = (values > min_depth) & (values <= max_depth)
    pixels = pixels[valid]
    return backproject(pixels, values[valid], intrinsics), pixels


def sample_depth(depth: Tensor, pixels: Tensor) -> Tensor:
    """Nearest-pixel depth look-up; out-of-image pixels read 0.

    Args:
        depth: (H, W).
        pixels: (N, 2) pixel coordinates (x, y).

    Returns:
        (N,) depth values.
    """
    height, width = depth.shape
    cols = torch.round(pixels[:, 0]).long()
    rows = torch.round(pixels[:, 1]).long()
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    flat = rows.clamp(0, height - 1) * width + cols.clamp(0, width - 1)
    values = depth.reshape(-1)[flat]
    return torch.where(inside, values, torch.zeros_like(values))


def zbuffer(points_cam: Tensor, intrinsics: Tensor, height: int, width: int, min_depth: float = 1e-3) -> Tensor:
    """Renders the nearest depth of a projected cloud per pixel.

    Args:
        points_cam: (N, 3) points in camera coordinates.
        intrinsics: (3, 3).
        height, width: image size.
        min_depth: points closer than this are ignored.

    Returns:
        (H, W) depth map; pixels that no point hits are 0.
    """
    pixels, depth = project(points_cam, intrinsics)
    cols = torch.round(pixels[:, 0]).long()
    rows = torch.round(pixels[:, 1]).long()
    keep = (depth > min_depth) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    flat = rows[keep] * width + cols[keep]
    buffer = torch.full((height * width,), float("inf"), dtype=points_cam.dtype, device=points_cam.device)
    buffer = buffer.scatter_reduce(0, flat, depth[keep], reduce="amin", include_self=True)
    buffer = torch.where(torch.isinf(buffer), torch.zeros_like(buffer), buffer)
    return buffer.reshape(height, width)


def scale_intrinsics(intrinsics: Tensor, scale_x: float, scale_y: float) -> Tensor:
    """Intrinsics of an image resized by (scale_x, scale_y), pixel-centre convention. (*, 3, 3)."""
    scaled = intrinsics.clone()
    scaled[..., 0, 0] = intrinsics[..., 0, 0] * scale_x
    scaled[..., 0, 1] = intrinsics[..., 0, 1] * scale_x
    scaled[..., 1, 1] = intrinsics[..., 1, 1] * scale_y
    scaled[..., 0, 2] = (intrinsics[..., 0, 2] + 0.5) * scale_x - 0.5
    scaled[..., 1, 2] = (intrinsics[..., 1, 2] + 0.5) * scale_y - 0.5
    return scaled
