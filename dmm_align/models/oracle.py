"""Extractions that read no assignment: the ground-truth oracle (the platform's self-check) and global chance.

Models built on them have no encoders, coarse or fine stage (every one ``none``): the correspondences come
from the batch alone, and everything downstream (hinge, geometry, pose, metrics) runs as for a learned model.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from dmm_align.geometry import apply_transform, backproject, inverse_transform
from dmm_align.models.base import Extraction
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, PairBatch

__all__ = ["OracleExtraction", "RandomExtraction"]


def _valid_pixels(depth: Tensor, max_depth: float) -> Tensor:
    """(N, 2) pixel coordinates (x, y) of valid depth in an (H, W) map."""
    rows, cols = torch.nonzero((depth > 0) & (depth <= max_depth), as_tuple=True)
    return torch.stack([cols, rows], dim=-1).to(depth.dtype)


@AXES["extraction"].register("oracle")
class OracleExtraction(Extraction):
    """Ground-truth correspondences: query pixels with valid depth, lifted and moved into the cloud frame
    with the GT pose, matched to their nearest cloud point when it lies within ``max_distance``.

    Args:
        num_correspondences: pixels sampled per pair.
        pixel_noise: Gaussian sigma added to the pixel coordinates (pixels).
        outlier_fraction: share of correspondences whose 3D point is replaced by a random cloud point.
        max_distance: a pixel without a cloud point this close (metres) has no ground-truth match.
        max_depth: depth beyond this is invalid (metres).
        seed: base seed; each pair draws from ``(seed, crc32(pair_id))`` so results are reproducible.
    """

    def __init__(
        self,
        num_correspondences: int = 1000,
        pixel_noise: float = 0.0,
        outlier_fraction: float = 0.0,
        max_distance: float = 0.0375,
        max_depth: float = 6.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not 0.0 <= outlier_fraction <= 1.0:
            raise ValueError(f"model.extraction.outlier_fraction must lie in [0, 1], got {outlier_fraction}")
        self.num_correspondences = num_correspondences
        self.pixel_noise = pixel_noise
        self.outlier_fraction = outlier_fraction
        self.max_distance = max_distance
        self.max_depth = max_depth
        self.seed = seed

    def _generator(self, pair_id: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, zlib.crc32(pair_id.encode())])

    def _match_sample(self, batch: PairBatch, index: int) -> Correspondences:
        rng = self._generator(batch.pair_id[index])
        depth = batch.depth[index]
        points = batch.points_of(index)
        pixels = _valid_pixels(depth, self.max_depth)
        if len(pixels) == 0 or len(points) == 0:
            return Correspondences.empty(points.device, points.dtype)
        chosen = torch.from_numpy(rng.choice(len(pixels), size=min(self.num_correspondences, len(pixels)), replace=False))
        pixels = pixels[chosen]
        z = depth[pixels[:, 1].long(), pixels[:, 0].long()]
        lifted = backproject(pixels, z, batch.intrinsics[index])
        in_cloud = apply_transform(lifted, inverse_transform(batch.cloud_to_image[index]))
        distance, nearest = cKDTree(points.cpu().numpy()).query(in_cloud.cpu().numpy(), k=1)
        keep = torch.from_numpy(distance < self.max_distance)
        pixels, nearest = pixels[keep], torch.from_numpy(nearest[keep.numpy()])
        matched = points[nearest]
        count = len(pixels)
        if self.pixel_noise > 0:
            pixels = pixels + torch.from_numpy(rng.normal(scale=self.pixel_noise, size=(count, 2))).to(pixels)
        num_outliers = int(round(self.outlier_fraction * count))
        if num_outliers:
            replaced = torch.from_numpy(rng.choice(count, size=num_outliers, replace=False))
            matched = matched.clone()
            matched[replaced] = points[torch.from_numpy(rng.integers(0, len(points), size=num_outliers))]
        return Correspondences(
            pixels=pixels,
            points=matched,
            weights=torch.ones(count, dtype=points.dtype, device=points.device),
            batch_index=torch.full((count,), index, dtype=torch.long, device=points.device),
        )

    def forward(self, assignment: object, batch: PairBatch) -> Correspondences:
        if not batch.has_ground_truth:
            raise ValueError("the oracle extraction needs query depth and GT poses in the batch")
        return Correspondences.cat([self._match_sample(batch, b) for b in range(batch.batch_size)])


@AXES["extraction"].register("random")
class RandomExtraction(Extraction):
    """Chance: random valid-depth pixels paired with random cloud points.

    Args:
        num_correspondences: correspondences per pair.
        max_depth: depth beyond this is invalid (metres).
        seed: base seed.
    """

    def __init__(self, num_correspondences: int = 1000, max_depth: float = 6.0, seed: int = 0) -> None:
        super().__init__()
        self.num_correspondences = num_correspondences
        self.max_depth = max_depth
        self.seed = seed

    def forward(self, assignment: object, batch: PairBatch) -> Correspondences:
        if batch.depth is None:
            raise ValueError("the random extraction draws pixels with valid depth: the batch needs query depth")
        parts = []
        for index in range(batch.batch_size):
            generator = torch.Generator().manual_seed(self.seed * 2**32 + zlib.crc32(batch.pair_id[index].encode()))
            pixels = _valid_pixels(batch.depth[index], self.max_depth)
            points = batch.points_of(index)
            count = min(self.num_correspondences, len(pixels)) if len(points) else 0
            pixel_index = torch.randperm(len(pixels), generator=generator)[:count]
            point_index = torch.randint(0, max(1, len(points)), (count,), generator=generator)
            parts.append(
                Correspondences(
                    pixels=pixels[pixel_index],
                    points=points[point_index],
                    weights=torch.ones(count, dtype=points.dtype, device=points.device),
                    batch_index=torch.full((count,), index, dtype=torch.long, device=points.device),
                )
            )
        return Correspondences.cat(parts)
