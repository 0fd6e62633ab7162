"""One interface per stage of the step. Every option of an axis is a subclass, registered by name.

The step (:meth:`dmm_align.models.module.RegistrationModule.model_step`) runs the stages in this order:

1. encode: :class:`ImageBackbone`, :class:`PointBackbone` -> :class:`PairFeatures`;
2. coarse: :class:`CoarseStage` -> patch pairs, their ground truth, the coarse loss;
3. fine: :class:`FineStage` -> the soft local assignment (per pixel its top-k candidate points);
4. round 0 of the loop: :class:`Extraction` -> :class:`Hinge` -> :class:`Geometry`;
5. rounds 1..L: :class:`Refinement` -> :class:`Extraction` -> :class:`Hinge` -> :class:`Geometry`;
6. teacher (training only): :class:`Teacher`;
7. pose (evaluation only): the pose solver (:class:`dmm_align.models.pose_solvers.PoseSolver`).

Each stage takes typed objects and returns a new one; none writes into its input.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor, nn

from dmm_align.models.features import ImageFeatures, PairFeatures, PointFeatures, PointPyramid, PyramidRecipe
from dmm_align.types import Correspondences, GeometricState, PairBatch, PoseEstimate

if TYPE_CHECKING:
    from dmm_align.models.matching.coarse import CoarseMatches
    from dmm_align.models.matching.fine import LocalAssignment

__all__ = [
    "ImageBackbone",
    "PointBackbone",
    "CoarseStage",
    "FineStage",
    "Extraction",
    "HingeInput",
    "HingeOutput",
    "Hinge",
    "Geometry",
    "Refinement",
    "RefinementOutput",
    "TeacherInput",
    "TeacherOutput",
    "Teacher",
    "zero_loss",
]


class ImageBackbone(nn.Module):
    """Image encoder: ``(B, C, h, w)`` network input -> image features (None when the axis is ``none``)."""

    def forward(self, image: Tensor) -> ImageFeatures | None:
        raise NotImplementedError


class PointBackbone(nn.Module):
    """Point encoder: packed clouds ``(sum N_b, 3)`` with ``lengths (B,)`` -> point features (or None).

    ``pyramid`` is the clouds' point graph when the data loader built it with this encoder's
    :meth:`pyramid_recipe` (an encoder without a graph has no recipe and ignores it).
    """

    def forward(self, points: Tensor, lengths: Tensor, pyramid: PointPyramid | None = None) -> PointFeatures | None:
        raise NotImplementedError

    def pyramid_recipe(self) -> PyramidRecipe | None:
        """What the encoder builds its point graph with; None: it builds none."""
        return None


class CoarseStage(nn.Module):
    """Coarse matching: both sides' features -> candidate patch pairs (+ their GT and the coarse loss)."""

    def forward(self, batch: PairBatch, feats: PairFeatures) -> CoarseMatches | None:
        raise NotImplementedError


class FineStage(nn.Module):
    """Fine matching inside the candidate patch pairs -> the soft local assignment."""

    def forward(self, batch: PairBatch, feats: PairFeatures, coarse: CoarseMatches | None) -> LocalAssignment | None:
        raise NotImplementedError


class Extraction(nn.Module):
    """The local assignment -> weighted correspondences for the hinge and the pose solver."""

    def forward(self, assignment: LocalAssignment | None, batch: PairBatch) -> Correspondences:
        raise NotImplementedError


@dataclass(frozen=True)
class HingeInput:
    """What the geometric hinge sees in one round of the loop.

    Attributes:
        batch: the batch.
        feats: both sides' features.
        assignment: the round's local assignment (None without a fine stage).
        correspondences: the round's extracted correspondences.
        initial_pose: the previous round's pose, a warm start (None in round 0).
        pose_needed: whether a later stage reads this round's pose (the next round's geometry, the
            teacher); a hinge solves no pose that nothing reads unless its own loss needs one.
        step: the optimizer steps taken so far (for warm-ups of training-only losses).
    """

    batch: PairBatch
    feats: PairFeatures
    assignment: LocalAssignment | None
    correspondences: Correspondences
    initial_pose: PoseEstimate | None
    pose_needed: bool
    step: int = 0


@dataclass(frozen=True)
class HingeOutput:
    """What the geometric hinge returns.

    Attributes:
        correspondences: the (possibly offset-corrected) correspondences: the evaluated pose is solved from
            these, and the metrics are measured on them.
        pose: the round's pose, None when none was needed.
        offsets_3d: (K, 3) residual corrections of the points (None without them).
        offsets_2d: (K, 2) residual corrections of the pixels (None without them).
        log_sigma: (K,) predicted log uncertainty per correspondence (None without it).
        losses: named, unweighted loss terms.
    """

    correspondences: Correspondences
    pose: PoseEstimate | None = None
    offsets_3d: Tensor | None = None
    offsets_2d: Tensor | None = None
    log_sigma: Tensor | None = None
    losses: dict[str, Tensor] = field(default_factory=dict)


class Hinge(nn.Module):
    """Turns the round's weighted correspondences into a pose (and, when differentiable, a pose loss)."""

    def forward(self, inputs: HingeInput) -> HingeOutput:
        raise NotImplementedError


class Geometry(nn.Module):
    """A pose -> the geometric state of the batch (z-buffer, per-candidate cues, and the pose's success)."""

    def forward(self, pose: PoseEstimate, batch: PairBatch, assignment: LocalAssignment | None) -> GeometricState:
        raise NotImplementedError


@dataclass(frozen=True)
class RefinementOutput:
    """What a refinement round returns.

    Attributes:
        assignment: the refined local assignment (its top-k slice edited).
        losses: named, unweighted loss terms of this round (summed over the rounds by the step).
    """

    assignment: LocalAssignment
    losses: dict[str, Tensor] = field(default_factory=dict)


class Refinement(nn.Module):
    """Refines the local assignment under the current geometric state (rounds 1..L of the loop); it edits
    the top-k slice, which the extraction then reads."""

    def forward(
        self, assignment: LocalAssignment, state: GeometricState, batch: PairBatch, feats: PairFeatures
    ) -> RefinementOutput:
        raise NotImplementedError


@dataclass(frozen=True)
class TeacherInput:
    """What the training-time teacher sees after the loop.

    Attributes:
        batch: the batch.
        feats: both sides' features.
        assignment: the final local assignment.
        pose: the final round's pose (None when the hinge solved none).
        state: the geometric state of that pose (None without a pose).
        gt_state: the geometric state of the GT pose.
        step: the optimizer steps taken so far (for the distillation's warm-up).
    """

    batch: PairBatch
    feats: PairFeatures
    assignment: LocalAssignment | None
    pose: PoseEstimate | None
    state: GeometricState | None
    gt_state: GeometricState | None
    step: int = 0


@dataclass(frozen=True)
class TeacherOutput:
    """Named, unweighted loss terms of the teacher."""

    losses: dict[str, Tensor] = field(default_factory=dict)


class Teacher(nn.Module):
    """Training-time teacher that feeds pose-induced geometry back into the features.

    Attributes:
        needs_state: whether it reads the final pose's and the GT pose's geometric states (the step solves
            and renders them only then).
    """

    needs_state: ClassVar[bool] = True

    def forward(self, inputs: TeacherInput) -> TeacherOutput:
        raise NotImplementedError


def zero_loss(reference: Tensor) -> Tensor:
    """A scalar zero on ``reference``'s device and dtype."""
    return torch.zeros((), dtype=reference.dtype, device=reference.device)
