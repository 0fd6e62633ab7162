"""Typed contracts passed between stages. Every stage returns a new object; none is mutated in place.

Naming: ``img_`` / ``pcd_`` for the image / point-cloud side, ``_c`` / ``_f`` for coarse / fine levels.
Pixel coordinates in :class:`Correspondences` are always (x=col, y=row) in the *original* image resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

__all__ = [
    "PairBatch",
    "Correspondences",
    "PatchPairs",
    "PoseEstimate",
    "GeometricState",
    "MatchingOutput",
    "StepOutput",
]


@dataclass(frozen=True)
class PairBatch:
    """A batch of image / point-cloud pairs.

    Attributes:
        image: (B, C, h, w) network input at the network's resolution (grayscale or RGB, normalized).
        depth: (B, H, W) query depth in metres at the original resolution, 0 = invalid.
        intrinsics: (B, 3, 3) camera matrices at the original resolution.
        image_scale: (B, 2) network size / original size as (sx, sy); network pixel = original * scale.
        points: (sum_b N_b, 3) packed clouds, each in its own cloud frame.
        lengths: (B,) number of points per sample.
        cloud_to_image: (B, 4, 4) ground-truth transform from the cloud frame to the query camera.
        scene: scene name per sample.
        pair_id: unique id per sample.
        overlap: (B,) overlap of the pair as the pair construction measured it.
    """

    image: Tensor
    depth: Tensor
    intrinsics: Tensor
    image_scale: Tensor
    points: Tensor
    lengths: Tensor
    cloud_to_image: Tensor
    scene: list[str]
    pair_id: list[str]
    overlap: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def point_offsets(self) -> Tensor:
        """(B + 1,) start offsets of each sample's points in :attr:`points`."""
        zero = torch.zeros(1, dtype=self.lengths.dtype, device=self.lengths.device)
        return torch.cat([zero, torch.cumsum(self.lengths, 0)])

    def points_of(self, index: int) -> Tensor:
        """(N_b, 3) points of sample ``index``."""
        offsets = self.point_offsets
        return self.points[offsets[index] : offsets[index + 1]]

    def to(self, device: torch.device | str) -> PairBatch:
        tensors = {
            name: getattr(self, name).to(device)
            for name in ("image", "depth", "intrinsics", "image_scale", "points", "lengths", "cloud_to_image", "overlap")
        }
        return replace(self, **tensors)


@dataclass(frozen=True)
class Correspondences:
    """Weighted 2D-3D correspondences of a batch, packed.

    Attributes:
        pixels: (K, 2) pixel coordinates (x, y) in the original image resolution.
        points: (K, 3) points in the cloud frame.
        weights: (K,) non-negative confidence per correspondence.
        batch_index: (K,) sample each correspondence belongs to.
    """

    pixels: Tensor
    points: Tensor
    weights: Tensor
    batch_index: Tensor

    def __post_init__(self) -> None:
        count = self.pixels.shape[0]
        if self.pixels.shape != (count, 2) or self.points.shape != (count, 3):
            raise ValueError(
                f"Correspondences need pixels (K, 2) and points (K, 3); got {tuple(self.pixels.shape)} "
                f"and {tuple(self.points.shape)}"
            )
        if self.weights.shape != (count,) or self.batch_index.shape != (count,):
            raise ValueError("Correspondences need weights (K,) and batch_index (K,)")

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    def of_sample(self, index: int) -> Correspondences:
        """The correspondences of sample ``index``."""
        mask = self.batch_index == index
        return Correspondences(self.pixels[mask], self.points[mask], self.weights[mask], self.batch_index[mask])

    def detach(self) -> Correspondences:
        return Correspondences(
            self.pixels.detach(), self.points.detach(), self.weights.detach(), self.batch_index
        )

    @staticmethod
    def empty(device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> Correspondences:
        return Correspondences(
            torch.zeros(0, 2, device=device, dtype=dtype),
            torch.zeros(0, 3, device=device, dtype=dtype),
            torch.zeros(0, device=device, dtype=dtype),
            torch.zeros(0, device=device, dtype=torch.long),
        )

    @staticmethod
    def cat(parts: list[Correspondences]) -> Correspondences:
        return Correspondences(
            torch.cat([p.pixels for p in parts]),
            torch.cat([p.points for p in parts]),
            torch.cat([p.weights for p in parts]),
            torch.cat([p.batch_index for p in parts]),
        )


@dataclass(frozen=True)
class PatchPairs:
    """Predicted coarse patch pairs (image patch, point node) of a batch, packed.

    Attributes:
        img_patch_index: (P,) flat index of the image patch in its patch grid.
        pcd_node_index: (P,) index of the point node in that sample's nodes.
        batch_index: (P,) sample of each pair.
        is_inlier: (P,) whether the pair is a ground-truth patch pair (for PIR); None when unknown.
    """

    img_patch_index: Tensor
    pcd_node_index: Tensor
    batch_index: Tensor
    is_inlier: Tensor | None = None


@dataclass(frozen=True)
class PoseEstimate:
    """Estimated cloud-to-image transforms.

    Attributes:
        transform: (B, 4, 4); identity where ``success`` is False.
        success: (B,) whether the solver returned a pose.
        source: which solver produced it ("ransac", "dpnp", ...).
        num_inliers: (B,) solver inliers (0 where unknown).
    """

    transform: Tensor
    success: Tensor
    source: str
    num_inliers: Tensor | None = None


@dataclass(frozen=True)
class GeometricState:
    """Geometry induced by a pose: what the loop feeds back to matching and features.

    Attributes:
        transform: (B, 4, 4) the pose it was computed from.
        depth: (B, H, W) z-buffer depth of the projected cloud, 0 where no point lands.
        visibility: (B, H, W) bool, a projected point lands there.
        residual: (K,) per-correspondence reprojection residual in pixels.
        point_depth: (K,) depth of each correspondence's 3D point in the camera.
        front_gap: (K,) point depth minus the z-buffer depth at the correspondence's pixel: ~0 on the front
            surface, > 0 behind it (occluded), < 0 in front (the point lands elsewhere); 0 where no point
            lands on that pixel or it lies outside the image.
    """

    transform: Tensor
    depth: Tensor
    visibility: Tensor
    residual: Tensor
    point_depth: Tensor
    front_gap: Tensor


@dataclass(frozen=True)
class MatchingOutput:
    """What a matcher returns for a batch.

    Attributes:
        correspondences: weighted correspondences for the pose solver.
        patch_pairs: predicted coarse patch pairs, None for matchers without patches (PIR is then null).
        losses: named, unweighted loss terms.
        fine: the fine-level matching state (per pixel its top-k candidates, soft weights, dustbin mass,
            GT local assignment and features; :class:`dmm_align.models.matching.matchers.FineMatches`),
            None for matchers without a fine level.
        diagnostics: named scalars to log beside the losses (not optimized), e.g. the fine stage's top-1
            accuracy against the GT assignment and its chance level.
    """

    correspondences: Correspondences
    patch_pairs: PatchPairs | None = None
    losses: dict[str, Tensor] = field(default_factory=dict)
    fine: Any = None
    diagnostics: dict[str, Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class StepOutput:
    """What the LightningModule's shared step returns to callbacks.

    Attributes:
        batch: the input batch.
        matching: the matcher's output (correspondences, patch pairs, loss terms).
        pose: the pose used for evaluation (PnP-RANSAC on the final correspondences at test time).
        loss: the weighted total loss (None when nothing is trainable).
        loss_terms: the unweighted named terms behind ``loss``.
        extra_poses: further poses to report (e.g. the hinge's differentiable pose), by source name.
    """

    batch: PairBatch
    matching: MatchingOutput
    pose: PoseEstimate
    loss: Tensor | None = None
    loss_terms: dict[str, Tensor] = field(default_factory=dict)
    extra_poses: dict[str, PoseEstimate] = field(default_factory=dict)
