"""Typed contracts passed between stages. Every stage returns a new object; none is mutated in place.

Naming: ``img_`` / ``pcd_`` for the image / point-cloud side, ``_c`` / ``_f`` for coarse / fine levels.
Pixel coordinates in :class:`Correspondences` are always (x=col, y=row) in the *original* image resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from dmm_align.models.features import PointPyramid
    from dmm_align.models.loop import LoopRound
    from dmm_align.models.matching.coarse import CoarseMatches
    from dmm_align.models.matching.fine import LocalAssignment

__all__ = [
    "PairBatch",
    "Correspondences",
    "PatchPairs",
    "PoseEstimate",
    "GeometricState",
    "StepOutput",
]


@dataclass(frozen=True)
class PairBatch:
    """A batch of image / point-cloud pairs.

    Ground truth is optional: a batch for inference (a user's image and cloud) has neither query depth nor
    GT pose, and every stage runs without them; training and the metrics need both.

    Attributes:
        image: (B, C, h, w) network input at the network's resolution (grayscale or RGB, normalized).
        depth: (B, H, W) query depth in metres at the original resolution, 0 = invalid; None without GT.
        intrinsics: (B, 3, 3) camera matrices at the original resolution.
        image_scale: (B, 2) network size / original size as (sx, sy); network pixel = original * scale.
        points: (sum_b N_b, 3) packed clouds, each in its own cloud frame.
        lengths: (B,) number of points per sample.
        cloud_to_image: (B, 4, 4) ground-truth transform from the cloud frame to the query camera; None
            without GT.
        scene: scene name per sample.
        pair_id: unique id per sample.
        overlap: (B,) overlap of the pair as the pair construction measured it (NaN where unknown).
        pcd_pyramid: the clouds' point graph when the data loader built it (beside the training step, in a
            worker; ``data.pyramid_in_loader``); the point encoder uses it when its recipe is the encoder's.
    """

    image: Tensor
    depth: Tensor | None
    intrinsics: Tensor
    image_scale: Tensor
    points: Tensor
    lengths: Tensor
    cloud_to_image: Tensor | None
    scene: list[str]
    pair_id: list[str]
    overlap: Tensor
    pcd_pyramid: PointPyramid | None = None

    @property
    def batch_size(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def has_ground_truth(self) -> bool:
        """Whether the batch carries query depth and GT poses (training, metrics)."""
        return self.depth is not None and self.cloud_to_image is not None

    @property
    def original_size(self) -> tuple[int, int]:
        """(H, W) of the original images, from the network size and ``image_scale``."""
        height, width = self.image.shape[-2:]
        return round(height / float(self.image_scale[0, 1])), round(width / float(self.image_scale[0, 0]))

    @property
    def point_batch_index(self) -> Tensor:
        """(sum N_b,) sample of each packed point."""
        return torch.repeat_interleave(torch.arange(self.batch_size, device=self.lengths.device), self.lengths)

    def without_ground_truth(self) -> PairBatch:
        """The same pairs as inference sees them: no query depth, no GT pose."""
        return replace(self, depth=None, cloud_to_image=None)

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
            name: None if getattr(self, name) is None else getattr(self, name).to(device)
            for name in ("image", "depth", "intrinsics", "image_scale", "points", "lengths", "cloud_to_image", "overlap")
        }
        pyramid = None if self.pcd_pyramid is None else self.pcd_pyramid.to(device)
        return replace(self, **tensors, pcd_pyramid=pyramid)


@dataclass(frozen=True)
class Correspondences:
    """Weighted 2D-3D correspondences of a batch, packed.

    Attributes:
        pixels: (K, 2) pixel coordinates (x, y) in the original image resolution.
        points: (K, 3) points in the cloud frame.
        weights: (K,) non-negative confidence per correspondence.
        batch_index: (K,) sample each correspondence belongs to.
        entries: (K, 3) long (patch pair, row, column) of each correspondence's entry in the local
            assignment it was extracted from, so that later stages can read both sides' features there;
            None when it came from elsewhere (the oracle, chance, a user's matches).
    """

    pixels: Tensor
    points: Tensor
    weights: Tensor
    batch_index: Tensor
    entries: Tensor | None = None

    def __post_init__(self) -> None:
        count = self.pixels.shape[0]
        if self.pixels.shape != (count, 2) or self.points.shape != (count, 3):
            raise ValueError(
                f"Correspondences need pixels (K, 2) and points (K, 3); got {tuple(self.pixels.shape)} "
                f"and {tuple(self.points.shape)}"
            )
        if self.weights.shape != (count,) or self.batch_index.shape != (count,):
            raise ValueError("Correspondences need weights (K,) and batch_index (K,)")
        if self.entries is not None and self.entries.shape != (count, 3):
            raise ValueError(f"Correspondences need entries (K, 3) or None; got {tuple(self.entries.shape)}")

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    def of_sample(self, index: int) -> Correspondences:
        """The correspondences of sample ``index``."""
        mask = self.batch_index == index
        entries = None if self.entries is None else self.entries[mask]
        return Correspondences(self.pixels[mask], self.points[mask], self.weights[mask], self.batch_index[mask], entries)

    def detach(self) -> Correspondences:
        return Correspondences(
            self.pixels.detach(), self.points.detach(), self.weights.detach(), self.batch_index, self.entries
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
        """Concatenated; entries are kept only when every part has them."""
        entries = [p.entries for p in parts]
        return Correspondences(
            torch.cat([p.pixels for p in parts]),
            torch.cat([p.points for p in parts]),
            torch.cat([p.weights for p in parts]),
            torch.cat([p.batch_index for p in parts]),
            torch.cat(entries) if parts and all(e is not None for e in entries) else None,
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
    """Geometry induced by a pose: what the loop feeds back to matching (refinement) and features (teacher).

    Per image it holds the z-buffer of the projected cloud; per candidate entry (i, j) of the local
    assignment (pixel i, its k candidate points j) the cues that say whether the match agrees with the
    pose. Differentiable in the pose where the geometry is (projections, residuals, depths); the z-buffer and
    the visibility test are not.

    Attributes:
        transform: (B, 4, 4) the pose it was computed from.
        depth: (B, H, W) z-buffer depth of the projected cloud at the original resolution, 0 where no point
            lands.
        visibility: (B, H, W) bool, a projected point lands there.
        residual: (P, m, k) reprojection residual |pi(K T x_j) - u_i| in pixels of each candidate.
        point_depth: (P, m, k) camera depth of each candidate point under the pose.
        front_gap: (P, m, k) candidate depth minus the z-buffer depth at its pixel u_i: ~0 on the front
            surface, > 0 behind it (occluded), < 0 in front of it; 0 where no point lands on u_i or u_i
            lies outside the image.
        visible: (P, m, k) bool, the candidate point is in front of the camera, projects inside the image
            and lies on the front surface at its own projection (within the geometry's tolerance).
        confidence: (P, m) each pixel's assignment mass off the dustbin, 1 - dustbin (0 on padded rows).
        success: (B,) whether the pose it was computed from is a solver's pose; where False (RANSAC found
            none: the identity) the state describes no estimate, and a refinement should not trust it.
            None when unknown.
    """

    transform: Tensor
    depth: Tensor
    visibility: Tensor
    residual: Tensor
    point_depth: Tensor
    front_gap: Tensor
    visible: Tensor
    confidence: Tensor
    success: Tensor | None = None


@dataclass(frozen=True)
class StepOutput:
    """What the LightningModule's shared step returns to callbacks: every stage's typed output.

    Attributes:
        batch: the input batch.
        coarse: the coarse stage's patch pairs and loss (None for models without one).
        assignment: the final local assignment (after the loop's refinements; None without a fine stage).
        rounds: the loop's rounds, round 0 first (extraction, hinge, geometric state of each).
        patch_pairs: the predicted patch pairs: the final assignment's, ``is_inlier`` by the reference
            (in-pair) PIR definition; for a model with a coarse stage and no fine stage, the coarse stage's
            (``is_inlier``: membership in its GT patch pairs); None without patches.
        pose: the evaluated pose: PnP-RANSAC on the final correspondences; None in training.
        loss: the weighted total loss (None when nothing is trainable).
        loss_terms: the unweighted named terms behind ``loss``.
        diagnostics: named scalars to log beside the losses (not optimized).
        extra_poses: further poses to report (e.g. the hinge's differentiable pose), by source name.
    """

    batch: PairBatch
    coarse: CoarseMatches | None
    assignment: LocalAssignment | None
    rounds: tuple[LoopRound, ...]
    patch_pairs: PatchPairs | None = None
    pose: PoseEstimate | None = None
    loss: Tensor | None = None
    loss_terms: dict[str, Tensor] = field(default_factory=dict)
    diagnostics: dict[str, Tensor] = field(default_factory=dict)
    extra_poses: dict[str, PoseEstimate] = field(default_factory=dict)

    @property
    def correspondences(self) -> Correspondences:
        """The correspondences the evaluated pose is solved from: the last round's, after the hinge."""
        return self.rounds[-1].hinge.correspondences
