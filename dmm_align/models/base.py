"""One interface per component axis. Every option of an axis is a subclass, registered by name."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from dmm_align.types import Correspondences, GeometricState, MatchingOutput, PairBatch, PoseEstimate

__all__ = ["ImageBackbone", "PointBackbone", "Matching", "Refinement", "Hinge", "HingeOutput", "Distillation"]


class ImageBackbone(nn.Module):
    """Image encoder: ``(B, C, h, w)`` network input -> image features (None when the axis is ``none``)."""

    def forward(self, image: Tensor) -> Any:
        raise NotImplementedError


class PointBackbone(nn.Module):
    """Point encoder: packed clouds ``(sum N_b, 3)`` with ``lengths (B,)`` -> point features (or None)."""

    def forward(self, points: Tensor, lengths: Tensor) -> Any:
        raise NotImplementedError


class Matching(nn.Module):
    """Matching formulation: the batch and both sides' features -> correspondences (+ patches, losses)."""

    def forward(self, batch: PairBatch, img_feats: Any, pcd_feats: Any) -> MatchingOutput:
        raise NotImplementedError


class Refinement(nn.Module):
    """Refines a matcher's output (e.g. geometry-aware matching-matrix diffusion)."""

    def forward(self, matching: MatchingOutput, batch: PairBatch) -> MatchingOutput:
        raise NotImplementedError


@dataclass(frozen=True)
class HingeOutput:
    """What the geometric hinge returns.

    Attributes:
        correspondences: the (possibly offset-corrected) correspondences.
        pose: the differentiable pose, None when the hinge does not solve one.
        state: the pose-induced geometric state, None without a pose.
        losses: named, unweighted loss terms.
    """

    correspondences: Correspondences
    pose: PoseEstimate | None = None
    state: GeometricState | None = None
    losses: dict[str, Tensor] = field(default_factory=dict)


class Hinge(nn.Module):
    """Turns weighted correspondences into a trainable pose state."""

    def forward(self, correspondences: Correspondences, batch: PairBatch) -> HingeOutput:
        raise NotImplementedError


class Distillation(nn.Module):
    """Training-time teacher that feeds pose-induced geometry back into the features; returns loss terms."""

    def forward(self, batch: PairBatch, img_feats: Any, hinge: HingeOutput) -> dict[str, Tensor]:
        raise NotImplementedError


def zero_loss(reference: Tensor) -> Tensor:
    """A scalar zero on ``reference``'s device and dtype."""
    return torch.zeros((), dtype=reference.dtype, device=reference.device)
