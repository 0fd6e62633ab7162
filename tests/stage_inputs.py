"""Shared inputs for the staged-pipeline tests: a tiny model size and a fixed two-sample batch.

The tiny size keeps every preset's weights small enough to store as a fixture; the batch holds two
textured slanted planes seen from different poses, each cloud its own plane's lifted depth, so every stage
has ground truth and the two samples differ.
"""

from __future__ import annotations

import math

import torch

from dmm_align.geometry import backproject, inverse_transform, pixel_grid, apply_transform
from dmm_align.geometry.se3 import make_transform, so3_exp
from dmm_align.types import PairBatch

TINY_SCALE = [
    "scale=cpu",
    "scale.image_height=96",
    "scale.image_width=128",
    "scale.point_cap=2000",
    "scale.img_channels=[8,16,16]",
    "scale.pcd_init_dim=4",
    "scale.feature_dim_c=16",
    "scale.feature_dim_f=16",
    "scale.hidden_dim=16",
    "scale.num_heads=2",
    "scale.patch_points=32",
]
"""Overrides that shrink the cpu scale's widths and inputs (same stages, same divisibility)."""


def _plane(seed: int, tilt: float, num_points: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(480, 640) depth of a slanted plane, (num_points, 3) lifted points (camera frame), and a pose."""
    generator = torch.Generator().manual_seed(seed)
    intrinsics = torch.tensor([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    pixels = pixel_grid(480, 640)
    depth = (2.0 + tilt * pixels[:, 0] + 0.0005 * pixels[:, 1]).reshape(480, 640)
    chosen = torch.randperm(pixels.shape[0], generator=generator)[:num_points]
    points_cam = backproject(pixels[chosen], depth.reshape(-1)[chosen], intrinsics)
    angle = torch.tensor([0.05, -0.1, 0.2]) * (seed + 1)
    cloud_to_image = make_transform(so3_exp(angle), torch.tensor([0.1, -0.05, 0.3]) * seed)
    points_cloud = apply_transform(points_cam, inverse_transform(cloud_to_image))
    return depth, points_cloud, cloud_to_image


def two_plane_batch(height: int = 96, width: int = 128, num_points: int = (1500, 1200)) -> PairBatch:
    """Two pairs in one batch: textured planes at different tilts and poses (network image height x width)."""
    depths, clouds, poses = zip(*(_plane(seed, tilt, n) for seed, tilt, n in ((0, 0.002, num_points[0]),
                                                                             (1, -0.001, num_points[1]))))
    generator = torch.Generator().manual_seed(7)
    image = torch.rand(2, 1, height, width, generator=generator) - 0.5
    image = image + 0.3 * torch.sin(torch.arange(width) * 2 * math.pi / 17)[None, None, None, :]
    intrinsics = torch.tensor([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    return PairBatch(
        image=image,
        depth=torch.stack(depths),
        intrinsics=intrinsics.expand(2, 3, 3).clone(),
        image_scale=torch.tensor([[width / 640, height / 480]] * 2),
        points=torch.cat(clouds),
        lengths=torch.tensor([len(c) for c in clouds]),
        cloud_to_image=torch.stack(poses),
        scene=["plane", "plane"],
        pair_id=["plane/0", "plane/1"],
        overlap=torch.ones(2),
    )
