"""The loop's geometry stage and the record of one loop round.

A round reads the local assignment, extracts correspondences, turns them into a pose with the hinge and
renders that pose's geometric state, which the next round's refinement and the teacher read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from dmm_align.geometry.state import geometric_state
from dmm_align.models.base import Geometry, HingeOutput
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, GeometricState, PairBatch, PoseEstimate

__all__ = ["LoopSettings", "LoopRound", "ZBufferGeometry", "Coupling", "FullCoupling", "Uncoupled"]


@dataclass(frozen=True)
class LoopSettings:
    """How the loop runs (``model.loop``).

    Attributes:
        iterations: L, the refinement rounds after round 0 (0: open loop, the refinement never runs).
    """

    iterations: int = 0

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"model.loop.iterations must be >= 0, got {self.iterations}")


@dataclass(frozen=True)
class LoopRound:
    """One round of the loop.

    Attributes:
        index: 0 for the open-loop round, 1..L for the refinement rounds.
        assignment: the local assignment the round extracted from (None without a fine stage).
        correspondences: the extracted correspondences.
        hinge: the hinge's output (its correspondences are the round's final ones).
        state: the geometric state of the hinge's pose (None when no later stage reads it).
        losses: the round's refinement loss terms (rounds 1..L; the hinge's are in ``hinge.losses``).
    """

    index: int
    assignment: LocalAssignment | None
    correspondences: Correspondences
    hinge: HingeOutput
    state: GeometricState | None
    losses: dict[str, Tensor] = dataclasses.field(default_factory=dict)


@AXES["geometry"].register("zbuffer")
class ZBufferGeometry(Geometry):
    """The geometric state of a pose (:func:`dmm_align.geometry.state.geometric_state`): the z-buffer of the
    projected cloud, and per candidate of the local assignment its reprojection residual, depth, front gap,
    visibility, and each pixel's confidence; padded rows get confidence 0 and padded candidates are not
    visible. It records whether each sample's pose is a solver's (``success``).

    Args:
        front_tolerance: a point within this depth (metres) of the z-buffer at its projection lies on the
            front surface (visible).
    """

    def __init__(self, front_tolerance: float = 0.05) -> None:
        super().__init__()
        if front_tolerance < 0:
            raise ValueError(f"front_tolerance must be >= 0, got {front_tolerance}")
        self.front_tolerance = front_tolerance

    def forward(self, pose: PoseEstimate, batch: PairBatch, assignment: LocalAssignment | None) -> GeometricState:
        if assignment is None:
            dtype, device = batch.points.dtype, batch.points.device
            candidate_points = torch.zeros(0, 0, 0, 3, dtype=dtype, device=device)
            candidate_pixels = torch.zeros(0, 0, 2, dtype=dtype, device=device)
            pair_batch = torch.zeros(0, dtype=torch.long, device=device)
            dustbin = torch.zeros(0, 0, dtype=dtype, device=device)
        else:
            candidate_points, candidate_pixels = assignment.candidate_points, assignment.pixels
            pair_batch, dustbin = assignment.pair_batch, assignment.dustbin
        state = geometric_state(
            pose.transform, batch.points, batch.lengths, batch.intrinsics, batch.original_size,
            candidate_points, candidate_pixels, pair_batch, dustbin, front_tolerance=self.front_tolerance,
        )
        if assignment is not None:
            real = torch.isfinite(assignment.topk_logits)  # (P, m, k) candidates that are real columns
            state = dataclasses.replace(
                state, visible=state.visible & real, confidence=state.confidence * assignment.row_mask,
            )
        return dataclasses.replace(state, success=pose.success)


class Coupling(torch.nn.Module):
    """How the loop's stages share the geometric state (Table 3's coupling axis): which round's state the
    refinement reads, and which pose the teacher reads."""

    def refinement_state(self, rounds: list[LoopRound]) -> GeometricState | None:
        """The state the next refinement round reads, given the rounds so far."""
        raise NotImplementedError

    def teacher_view(self, pose: PoseEstimate | None, state: GeometricState | None) -> tuple[PoseEstimate | None, GeometricState | None]:
        """The pose and state the teacher reads."""
        raise NotImplementedError


@AXES["coupling"].register("full")
class FullCoupling(Coupling):
    """Everything coupled through the shared state: each refinement round reads the previous round's state,
    and the teacher reads the final pose as it is, so its signal reaches the pose (and through a
    differentiable hinge the matcher)."""

    def refinement_state(self, rounds: list[LoopRound]) -> GeometricState | None:
        return rounds[-1].state

    def teacher_view(self, pose: PoseEstimate | None, state: GeometricState | None) -> tuple[PoseEstimate | None, GeometricState | None]:
        return pose, state


@AXES["coupling"].register("uncoupled")
class Uncoupled(Coupling):
    """Table 3's "coexistence without coupling": every refinement round reads round 0's state (the initial
    pose's geometry, not updated in the loop), and the teacher reads a detached pose and state (no teacher
    gradient reaches the pose)."""

    def refinement_state(self, rounds: list[LoopRound]) -> GeometricState | None:
        return rounds[0].state

    def teacher_view(self, pose: PoseEstimate | None, state: GeometricState | None) -> tuple[PoseEstimate | None, GeometricState | None]:
        if pose is not None:
            pose = dataclasses.replace(pose, transform=pose.transform.detach())
        if state is not None:
            state = dataclasses.replace(
                state, transform=state.transform.detach(), residual=state.residual.detach(),
                point_depth=state.point_depth.detach(), front_gap=state.front_gap.detach(),
            )
        return pose, state
