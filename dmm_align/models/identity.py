"""The ``none`` option of each axis: the stage is absent and passes its input through unchanged."""

from __future__ import annotations

from torch import Tensor

from dmm_align.models.base import Distillation, Hinge, HingeOutput, ImageBackbone, PointBackbone, Refinement
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, MatchingOutput, PairBatch

__all__ = ["NoImageBackbone", "NoPointBackbone", "NoRefinement", "NoHinge", "NoDistillation"]


@AXES["image_backbone"].register("none")
class NoImageBackbone(ImageBackbone):
    """No image features, for matchers that use none (the oracle)."""

    def forward(self, image: Tensor) -> None:
        return None


@AXES["point_backbone"].register("none")
class NoPointBackbone(PointBackbone):
    """No point features, for matchers that use none (the oracle)."""

    def forward(self, points: Tensor, lengths: Tensor) -> None:
        return None


@AXES["refinement"].register("none")
class NoRefinement(Refinement):
    """Returns the matcher's output unchanged."""

    def forward(self, matching: MatchingOutput, batch: PairBatch) -> MatchingOutput:
        return matching


@AXES["hinge"].register("none")
class NoHinge(Hinge):
    """No differentiable pose: correspondences pass through, the pose comes from the pose solver alone."""

    def forward(self, correspondences: Correspondences, batch: PairBatch) -> HingeOutput:
        return HingeOutput(correspondences)


@AXES["distillation"].register("none")
class NoDistillation(Distillation):
    """No teacher: no loss terms."""

    def forward(self, batch: PairBatch, img_feats: object, hinge: HingeOutput) -> dict[str, Tensor]:
        return {}
