"""The ``none`` option of each axis: the stage is absent and passes its input through unchanged."""

from __future__ import annotations

from torch import Tensor

from dmm_align.models.base import (
    HingeInput,
    HingeOutput,
    Hinge,
    ImageBackbone,
    PointBackbone,
    Refinement,
    RefinementOutput,
    Teacher,
    TeacherInput,
    TeacherOutput,
)
from dmm_align.models.features import PairFeatures, PointPyramid
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.models.pose_solvers import RansacP3P
from dmm_align.registry import AXES
from dmm_align.types import GeometricState, PairBatch

__all__ = ["NoImageBackbone", "NoPointBackbone", "NoRefinement", "NoHinge", "NoTeacher"]


@AXES["image_backbone"].register("none")
class NoImageBackbone(ImageBackbone):
    """No image features, for models that use none (the oracle)."""

    def forward(self, image: Tensor) -> None:
        return None


@AXES["point_backbone"].register("none")
class NoPointBackbone(PointBackbone):
    """No point features, for models that use none (the oracle)."""

    def forward(self, points: Tensor, lengths: Tensor, pyramid: PointPyramid | None = None) -> None:
        return None


@AXES["refinement"].register("none")
class NoRefinement(Refinement):
    """Returns the assignment unchanged."""

    def forward(
        self, assignment: LocalAssignment, state: GeometricState, batch: PairBatch, feats: PairFeatures
    ) -> RefinementOutput:
        return RefinementOutput(assignment)


@AXES["hinge"].register("none")
class NoHinge(Hinge):
    """No differentiable pose: the correspondences pass through unchanged, and a round's pose, when a later
    stage reads it, comes from the non-differentiable PnP-RANSAC (no gradient reaches the matcher).

    Args:
        iterations: RANSAC iterations of a round's pose (a training-time budget; the evaluated pose is the
            pose solver's, with the protocol's iterations).
        reprojection_error: inlier threshold in pixels.
        confidence: RANSAC confidence.
        seed: OpenCV RNG seed.
    """

    def __init__(self, iterations: int = 1000, reprojection_error: float = 8.0, confidence: float = 0.99, seed: int = 0) -> None:
        super().__init__()
        self.solver = RansacP3P(iterations, reprojection_error, confidence, seed)

    def forward(self, inputs: HingeInput) -> HingeOutput:
        if not inputs.pose_needed:
            return HingeOutput(inputs.correspondences)
        batch = inputs.batch
        pose = self.solver(inputs.correspondences.detach(), batch.intrinsics, batch.batch_size)
        return HingeOutput(inputs.correspondences, pose)


@AXES["teacher"].register("none")
class NoTeacher(Teacher):
    """No teacher: no loss terms, and no geometric state is rendered for it."""

    needs_state = False

    def forward(self, inputs: TeacherInput) -> TeacherOutput:
        return TeacherOutput()
