"""Stand-in options, one per stage axis: each is one class that a config selects with ``_target_``, keeps
the real option's arguments, and changes the step's output in a way a test can see."""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from dmm_align.models.base import HingeInput, HingeOutput, RefinementOutput, TeacherInput, TeacherOutput
from dmm_align.models.features import ImageFeatures, PairFeatures, PointFeatures
from dmm_align.models.identity import NoHinge, NoRefinement, NoTeacher
from dmm_align.models.image.resnet_fpn import ResNetFPN
from dmm_align.models.loop import ZBufferGeometry
from dmm_align.models.matching.coarse import CoarseMatches, CoarseMatching
from dmm_align.models.matching.extraction import BestPerRow
from dmm_align.models.matching.fine import LocalAssignment, LocalMatching
from dmm_align.models.matching.formulations import FineAssignment, StrictDS
from dmm_align.models.point.kpconv_fpn import KPConvFPN
from dmm_align.models.pose_solvers import RansacP3P
from dmm_align.types import Correspondences, GeometricState, PairBatch, PoseEstimate

MODULE = __name__


class FlippedImageBackbone(ResNetFPN):
    """The image features of the image flipped left-right."""

    def forward(self, image: Tensor) -> ImageFeatures:
        return super().forward(image.flip(-1))


class NoisyPointBackbone(KPConvFPN):
    """Point features with a constant added to the fine features."""

    def forward(self, points: Tensor, lengths: Tensor, pyramid=None) -> PointFeatures:
        feats = super().forward(points, lengths, pyramid)
        return dataclasses.replace(feats, feats_f=feats.feats_f + 1.0)


class FirstPairsCoarse(CoarseMatching):
    """Keeps only the first half of each batch's candidate patch pairs."""

    def forward(self, batch: PairBatch, feats: PairFeatures) -> CoarseMatches:
        coarse = super().forward(batch, feats)
        keep = torch.arange(len(coarse.pairs.batch_index)) < len(coarse.pairs.batch_index) // 2
        pairs = coarse.pairs
        kept = dataclasses.replace(
            pairs, img_patch_index=pairs.img_patch_index[keep], pcd_node_index=pairs.pcd_node_index[keep],
            batch_index=pairs.batch_index[keep], is_inlier=None if pairs.is_inlier is None else pairs.is_inlier[keep],
        )
        return dataclasses.replace(coarse, pairs=kept)


class NegatedLocalMatching(LocalMatching):
    """Fine matching on negated pixel features (the least similar point wins)."""

    def forward(self, batch: PairBatch, feats: PairFeatures, coarse: CoarseMatches | None) -> LocalAssignment:
        img = dataclasses.replace(feats.img, feats_f=-feats.img.feats_f)
        return super().forward(batch, PairFeatures(img, feats.pcd), coarse)


class ReversedStrictDS(StrictDS):
    """Strict DS on negated scores: the least similar point wins."""

    def forward(self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None) -> FineAssignment:
        return dataclasses.replace(super().forward(-scores, row_mask, col_mask, pair_seeds), scores=scores)


class FirstSampleExtraction(BestPerRow):
    """The rule of BestPerRow, keeping only the first sample's correspondences."""

    def forward(self, assignment: LocalAssignment | None, batch: PairBatch) -> Correspondences:
        correspondences = super().forward(assignment, batch)
        keep = correspondences.batch_index == 0
        return Correspondences(
            correspondences.pixels[keep], correspondences.points[keep], correspondences.weights[keep],
            correspondences.batch_index[keep],
        )


class SecondCandidateRefinement(NoRefinement):
    """Swaps each row's first two candidates (the extraction then reads the second best); in training its
    loss is the slice's mean weight."""

    def forward(self, assignment: LocalAssignment, state: GeometricState, batch: PairBatch, feats: PairFeatures) -> RefinementOutput:
        assert state is not None, "a refinement round always has the previous round's state"
        order = torch.tensor([1, 0, *range(2, assignment.num_candidates)])
        return RefinementOutput(dataclasses.replace(
            assignment,
            topk_index=assignment.topk_index[..., order],
            topk_logits=assignment.topk_logits[..., order],
            topk_log_weights=assignment.topk_log_weights[..., order],
            topk_weights=assignment.topk_weights[..., order],
        ), {"stand_in_refinement": assignment.topk_weights.mean()} if self.training else {})


class ShiftedPixelsHinge(NoHinge):
    """Moves every pixel 3 px right (as a 2D offset would) and reports the offsets."""

    def forward(self, inputs: HingeInput) -> HingeOutput:
        c = inputs.correspondences
        offsets = torch.tensor([3.0, 0.0]).expand_as(c.pixels)
        moved = Correspondences(c.pixels + offsets, c.points, c.weights, c.batch_index)
        out = super().forward(dataclasses.replace(inputs, correspondences=moved))
        return dataclasses.replace(out, offsets_2d=offsets)


class ZeroConfidenceGeometry(ZBufferGeometry):
    """The z-buffer state with every confidence set to 0."""

    def forward(self, pose: PoseEstimate, batch: PairBatch, assignment: LocalAssignment | None) -> GeometricState:
        state = super().forward(pose, batch, assignment)
        return dataclasses.replace(state, confidence=torch.zeros_like(state.confidence))


class FeatureNormTeacher(NoTeacher):
    """A teacher whose loss is the mean squared fine image feature (it reads the states)."""

    needs_state = True

    def forward(self, inputs: TeacherInput) -> TeacherOutput:
        assert inputs.gt_state is not None and inputs.state is not None
        return TeacherOutput({"stand_in": inputs.feats.img.feats_f.pow(2).mean()})


class IdentityPoseSolver(RansacP3P):
    """Every pose the identity, every one a success."""

    source = "identity"

    def forward(self, correspondences: Correspondences, intrinsics: Tensor, batch_size: int, iterations: int | None = None) -> PoseEstimate:
        eye = torch.eye(4, dtype=correspondences.points.dtype).repeat(batch_size, 1, 1)
        return PoseEstimate(eye, torch.ones(batch_size, dtype=torch.bool), self.source, torch.zeros(batch_size, dtype=torch.long))
