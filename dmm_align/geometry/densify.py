"""Differentiable densification: a cloud under a pose -> a dense depth map (soft splatting + normalized
convolution), with gradients to the pose and the points.

Each point in front of the camera is projected at the output resolution and splatted bilinearly into its four
neighbouring pixels with weight ``bilinear * exp(-(z - z_near) / tau)``, ``z_near`` the nearest point splatted
into that pixel: a soft z-test, the nearest surface dominates a pixel, while every point keeps a gradient (a
hard z-buffer has none). The splatted depth and
weight are then spread by a normalized convolution with a Gaussian (``sum K * w z / sum K * w``), which fills
the holes between projected points. Everything is batched tensor arithmetic (``index_add`` and ``conv2d``):
no loop over pixels or points, the same on CPU and GPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from dmm_align.geometry.se3 import apply_transform

__all__ = ["DenseDepth", "densify_depth", "gaussian_kernel"]


@dataclass(frozen=True)
class DenseDepth:
    """Output of :func:`densify_depth`.

    Attributes:
        depth: (B, h, w) dense depth (metres), 0 where nothing is near.
        coverage: (B, h, w) in [0, 1): how many projected points are near each pixel, ``1 - exp(-n / kappa)``
            with n the blurred bilinear splat count (a soft visibility of the rendered surface).
    """

    depth: Tensor
    coverage: Tensor


def gaussian_kernel(sigma: float, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> Tensor:
    """(1, 1, s, s) normalized Gaussian, s = 2 ceil(2 sigma) + 1.

    Example:
        >>> kernel = gaussian_kernel(1.0)
        >>> tuple(kernel.shape), round(float(kernel.sum()), 6)
        ((1, 1, 5, 5), 1.0)
    """
    radius = max(int(math.ceil(2 * sigma)), 1)
    x = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = g[:, None] * g[None, :]
    return (kernel / kernel.sum())[None, None]


def densify_depth(
    transform: Tensor,
    points: Tensor,
    lengths: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    out_size: tuple[int, int],
    tau: float = 0.1,
    sigma_px: float = 1.0,
    kappa: float = 1.0,
    min_depth: float = 1e-3,
) -> DenseDepth:
    """Dense depth of each sample's cloud under its pose, at ``out_size``.

    Args:
        transform: (B, 4, 4) cloud-to-camera poses (differentiable).
        points: (sum N_b, 3) packed clouds in their cloud frames (differentiable).
        lengths: (B,) points per sample.
        intrinsics: (B, 3, 3) at the original resolution ``image_size``.
        image_size: (H, W) of the original image.
        out_size: (h, w) of the output map.
        tau: the soft z-test's depth scale (metres): a point ``tau`` behind the nearest one at a pixel weighs
            ``1 / e`` as much.
        sigma_px: the normalized convolution's Gaussian, in output pixels.
        kappa: the coverage's count scale.
        min_depth: points at or below this camera depth are left out.

    Returns:
        A :class:`DenseDepth`.

    Example:
        >>> K = torch.tensor([[[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]])
        >>> xy = torch.stack(torch.meshgrid(torch.linspace(-0.6, 0.6, 40), torch.linspace(-0.5, 0.5, 30),
        ...                                 indexing="xy"), -1).reshape(-1, 2)
        >>> plane = torch.cat([xy, torch.full((xy.shape[0], 1), 2.0)], 1)
        >>> dense = densify_depth(torch.eye(4)[None], plane, torch.tensor([plane.shape[0]]), K, (48, 64), (12, 16))
        >>> bool(((dense.depth[0, 3:9, 4:12] - 2.0).abs() < 1e-3).all())
        True
    """
    height, width = image_size
    out_h, out_w = out_size
    batch = transform.shape[0]
    dtype, device = points.dtype, points.device
    point_batch = torch.repeat_interleave(torch.arange(batch, device=lengths.device), lengths).to(device)
    cam = apply_transform(points[:, None, :], transform[point_batch])[:, 0]  # (N, 3)
    z = cam[:, 2]
    front = z > min_depth
    z_safe = torch.where(front, z, torch.ones_like(z))
    scale = torch.tensor([out_w / width, out_h / height], dtype=dtype, device=device)
    k = intrinsics[point_batch].to(dtype)
    uv = (cam[:, :2] / z_safe[:, None] * k[:, [0, 1], [0, 1]] + k[:, :2, 2]) * scale - 0.5  # output pixel centres
    x0, y0 = uv[:, 0].floor(), uv[:, 1].floor()
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    corners = []
    for dx, dy, bilinear in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        col, row = (x0 + dx).long(), (y0 + dy).long()
        inside = front & (col >= 0) & (col < out_w) & (row >= 0) & (row < out_h)
        flat = (point_batch * out_h + row.clamp(0, out_h - 1)) * out_w + col.clamp(0, out_w - 1)
        corners.append((flat, bilinear * inside, inside))
    # the soft z-test is relative to the nearest point splatted into each pixel: its surface weighs 1 there,
    # one tau behind it 1 / e, whatever the depth of the rest of the scene
    cells = batch * out_h * out_w
    near = torch.full((cells,), float("inf"), dtype=dtype, device=device)
    for flat, _, inside in corners:
        near = near.scatter_reduce(0, flat, torch.where(inside, z_safe, torch.full_like(z_safe, float("inf"))), "amin")
    weight_sum = torch.zeros(cells, dtype=dtype, device=device)
    depth_sum = torch.zeros_like(weight_sum)
    count_sum = torch.zeros_like(weight_sum)
    for flat, hit, inside in corners:
        gap = torch.where(inside, z_safe - near[flat], torch.zeros_like(z_safe))
        weight = hit * torch.exp(-gap.clamp_min(0.0) / tau)
        weight_sum = weight_sum.index_add(0, flat, weight)
        depth_sum = depth_sum.index_add(0, flat, weight * z_safe)
        count_sum = count_sum.index_add(0, flat, hit)
    kernel = gaussian_kernel(sigma_px, dtype, device)
    pad = kernel.shape[-1] // 2
    weight_map = F.conv2d(weight_sum.reshape(batch, 1, out_h, out_w), kernel, padding=pad)[:, 0]
    depth_map = F.conv2d(depth_sum.reshape(batch, 1, out_h, out_w), kernel, padding=pad)[:, 0]
    # where (almost) nothing landed, the ratio is undefined: depth 0 there, with no gradient through 0 / 0
    some = weight_map > 1e-6
    depth = torch.where(some, depth_map / torch.where(some, weight_map, torch.ones_like(weight_map)), torch.zeros_like(depth_map))
    count_map = F.conv2d(count_sum.reshape(batch, 1, out_h, out_w), kernel, padding=pad)[:, 0]
    coverage = 1.0 - torch.exp(-count_map / kappa)
    return DenseDepth(depth, coverage)
