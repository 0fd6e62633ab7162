"""The fine stage: inside each candidate patch pair, the small proper matrix of that patch's fine pixels x
that node's points, turned into a soft local assignment by the formulation (the ``formulation`` axis), and
per pixel its top-k candidate points for the loop's refinement and the extraction.

No dense all-pixels x all-points matrix is ever built: the cost is linear in the number of patch pairs.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass

import torch
from torch import Tensor

from dmm_align.geometry import apply_transform, project
from dmm_align.models.base import FineStage
from dmm_align.models.features import PairFeatures
from dmm_align.models.matching.coarse import CoarseMatches, PatchGroundTruth
from dmm_align.models.matching.formulations import FineAssignment, FineFormulation, topk_candidates
from dmm_align.models.matching.losses import correspondence_circle_loss
from dmm_align.models.matching.patches import (
    FinePixelGeometry,
    PointPixelMatches,
    ground_truth_from_mask,
    local_correspondence_mask,
    network_to_original,
    point_pixel_matches,
)
from dmm_align.models.point.ops import gather_padded
from dmm_align.registry import AXES
from dmm_align.types import PairBatch, PatchPairs

__all__ = ["LocalAssignment", "LocalMatching", "NoFine", "fine_diagnostics", "pair_seeds"]


@dataclass(frozen=True)
class LocalAssignment:
    """The soft local assignment of a batch, per candidate patch pair (P pairs, m pixels, n points each).

    The top-k slice (``topk_*``, ``log_dustbin``) is what the loop's refinement edits and what the
    extraction reads; ``plan`` keeps the formulation's full output for its loss.

    Attributes:
        patch_pairs: the candidate patch pairs; ``is_inlier`` by the reference PIR definition (some pixel of
            the image patch corresponds to some point of the node's patch), None without ground truth.
        pair_batch: (P,) sample of each patch pair.
        pixels: (P, m, 2) original-resolution (x, y) of each row's pixel.
        point_index: (P, n) fine point index of each column, padded with N_f.
        points: (P, n, 3) column points in the cloud frame (padding: 0).
        col_mask: (P, n) real columns.
        img_feats: (P, m, C) fine pixel features.
        pcd_feats: (P, n, C) fine point features.
        scores: (P, m, n) the formulation's input logits.
        plan: the formulation's output (log assignment with dustbin mass, soft weights).
        gt_col: (P, m) GT column per row (n = none); None without ground truth.
        gt_row: (P, n) GT row per column (m = none); None without ground truth.
        topk_index: (P, m, k) each row's top-k candidate columns, best first.
        topk_logits: (P, m, k) their scores in the formulation's output (``FineAssignment.scores``: the fine
            scores, chance's random confidences), ``-inf`` for padding.
        topk_log_weights: (P, m, k) their log assignment (``-inf`` for padding).
        topk_weights: (P, m, k) their soft weights.
        log_dustbin: (P, m) each row's log dustbin (unmatched) mass.
        losses: the fine stage's named, unweighted loss terms (training).
        diagnostics: named scalars to log (the fine top-1 against its chance).
        refinement_state: what a refinement carries from one loop round to the next (e.g. the matrix
            diffusion's E_t), None before the first refinement round.
    """

    patch_pairs: PatchPairs
    pair_batch: Tensor
    pixels: Tensor
    point_index: Tensor
    points: Tensor
    col_mask: Tensor
    img_feats: Tensor
    pcd_feats: Tensor
    scores: Tensor
    plan: FineAssignment
    gt_col: Tensor | None
    gt_row: Tensor | None
    topk_index: Tensor
    topk_logits: Tensor
    topk_log_weights: Tensor
    topk_weights: Tensor
    log_dustbin: Tensor
    losses: dict[str, Tensor] = dataclasses.field(default_factory=dict)
    diagnostics: dict[str, Tensor] = dataclasses.field(default_factory=dict)
    refinement_state: object | None = None

    @property
    def num_candidates(self) -> int:
        return int(self.topk_index.shape[-1])

    @property
    def dustbin(self) -> Tensor:
        """(P, m) each row's dustbin mass in [0, 1] (0 on padded rows)."""
        return self.log_dustbin.exp()

    @property
    def row_mask(self) -> Tensor:
        """(P, m) real rows."""
        return self.plan.row_mask

    @property
    def candidate_points(self) -> Tensor:
        """(P, m, k, 3) each row's candidate points in the cloud frame."""
        num_pairs, num_rows, k = self.topk_index.shape
        flat = self.topk_index.reshape(num_pairs, num_rows * k)
        return self.points.gather(1, flat[..., None].expand(-1, -1, 3)).reshape(num_pairs, num_rows, k, 3)


def pair_seeds(batch: PairBatch, pair_batch: Tensor) -> Tensor:
    """(P,) long, a seed per patch pair from its image / cloud pair's id (CRC32), on ``pair_batch``'s device."""
    per_sample = torch.tensor([zlib.crc32(pair_id.encode()) for pair_id in batch.pair_id], dtype=torch.long)
    return per_sample.to(pair_batch.device)[pair_batch]


@AXES["fine"].register("local")
class LocalMatching(FineStage):
    """Fine matching inside each candidate patch pair.

    Args:
        formulation: the fine formulation (scores -> assignment, and its loss).
        num_candidates: k, each row's candidates exposed for refinement and extraction.
        distance_3d, distance_2d: ground-truth correspondence thresholds (metres, original pixels).
        gt_mutual: the fine GT assignment keeps only mutual nearest neighbours (one-to-one); by default
            every pixel takes its nearest point within the thresholds (:func:`ground_truth_from_mask`).
        descriptor_correspondences: M; when > 0, training adds 2D3D-MATR's fine loss as the term
            ``fine_desc``: a circle loss over M GT pixel-point correspondences sampled over the whole pair
            (:func:`correspondence_circle_loss`), whose negatives lie anywhere in the scene. The formulation's
            own loss only sees the hard negatives inside each patch pair, from which the fine features learn
            slowly.
        descriptor_negative_3d, descriptor_negative_2d: its negative radii (metres, original pixels).
    """

    def __init__(
        self,
        formulation: FineFormulation,
        num_candidates: int = 4,
        distance_3d: float = 0.0375,
        distance_2d: float = 8.0,
        gt_mutual: bool = False,
        descriptor_correspondences: int = 0,
        descriptor_negative_3d: float = 0.1,
        descriptor_negative_2d: float = 12.0,
    ) -> None:
        super().__init__()
        if descriptor_correspondences < 0:
            raise ValueError(f"descriptor_correspondences must be >= 0, got {descriptor_correspondences}")
        if num_candidates < 1:
            raise ValueError(f"num_candidates must be >= 1, got {num_candidates}")
        self.formulation = formulation
        self.num_candidates = num_candidates
        self.distance_3d = distance_3d
        self.distance_2d = distance_2d
        self.gt_mutual = gt_mutual
        self.descriptor_correspondences = descriptor_correspondences
        self.descriptor_negative_3d = descriptor_negative_3d
        self.descriptor_negative_2d = descriptor_negative_2d

    def forward(self, batch: PairBatch, feats: PairFeatures, coarse: CoarseMatches | None) -> LocalAssignment:
        if coarse is None or feats.img is None or feats.pcd is None:
            raise ValueError("the fine stage needs a coarse stage and both sides' features")
        pairs = coarse.pairs
        rows = coarse.img_patches.fine_index[pairs.img_patch_index]  # (P, m)
        feats_f = feats.img.feats_f.flatten(2).transpose(1, 2)  # (B, H_f W_f, C)
        img_f = feats_f[pairs.batch_index[:, None], rows]  # (P, m, C)
        point_index = coarse.node_patches.index[pairs.pcd_node_index]  # (P, n)
        col_mask = point_index < feats.pcd.points_f.shape[0]
        pcd_f = gather_padded(feats.pcd.feats_f, point_index)
        points = gather_padded(feats.pcd.points_f, point_index)
        scores = self.formulation.scores(img_f, pcd_f)
        row_mask = torch.ones(rows.shape, dtype=torch.bool, device=rows.device)
        plan = self.formulation(scores, row_mask, col_mask, pair_seeds(batch, pairs.batch_index))
        pixels_net = coarse.img_patches.pixels_net[rows]  # (P, m, 2)
        pixels = network_to_original(pixels_net, batch.image_scale[pairs.batch_index][:, None, :])
        gt_col = gt_row = is_inlier = None
        if coarse.ground_truth is not None:
            gt_col, gt_row, is_inlier = self._ground_truth(batch, coarse.ground_truth, pairs, rows, pixels, points, col_mask)
        k = min(self.num_candidates, scores.shape[-1])
        # the slice carries the formulation's output scores (chance: its random confidences), which the
        # extraction's cap ranks by, so a refinement that edits the slice changes the ranking too
        plan_scores = plan.scores if plan.scores is not None else scores
        topk_index, topk_logits, topk_weights, _ = topk_candidates(plan, plan_scores, k)
        topk_log_weights = torch.where(
            torch.isfinite(topk_logits),
            plan.log_assignment[:, : plan.num_rows, : plan.num_cols].gather(2, topk_index),
            float("-inf"),
        )
        losses = {}
        if self.training:
            losses["fine"] = self.formulation.loss(plan, gt_col, gt_row)
            if self.descriptor_correspondences:
                losses["fine_desc"] = self._descriptor_loss(batch, feats, coarse.ground_truth)
        assignment = LocalAssignment(
            dataclasses.replace(pairs, is_inlier=is_inlier), pairs.batch_index, pixels, point_index, points,
            col_mask, img_f, pcd_f, scores, plan, gt_col, gt_row, topk_index, topk_logits, topk_log_weights,
            topk_weights, plan.row_dustbin, losses,
        )
        return dataclasses.replace(assignment, diagnostics=fine_diagnostics(assignment))

    @torch.no_grad()
    def _ground_truth(
        self,
        batch: PairBatch,
        ground_truth: PatchGroundTruth,
        pairs: PatchPairs,
        rows: Tensor,
        pixels: Tensor,
        points: Tensor,
        col_mask: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(P, m) GT columns, (P, n) GT rows and (P,) the reference PIR's correct pairs."""
        lifted = torch.stack([g.points_cloud for g in ground_truth.pixels])[pairs.batch_index[:, None], rows]
        valid = torch.stack([g.valid for g in ground_truth.pixels])[pairs.batch_index[:, None], rows]
        cam = apply_transform(points, batch.cloud_to_image[pairs.batch_index])
        projected, _ = project(cam, batch.intrinsics[pairs.batch_index])
        mask, dist_3d = local_correspondence_mask(
            pixels, lifted, valid, points, projected, col_mask, self.distance_3d, self.distance_2d
        )
        gt_col, gt_row = ground_truth_from_mask(mask, dist_3d, self.gt_mutual)
        return gt_col, gt_row, mask.flatten(1).any(dim=1)

    def _descriptor_loss(self, batch: PairBatch, feats: PairFeatures, ground_truth: PatchGroundTruth) -> Tensor:
        """The ``fine_desc`` term: the mean over samples of :meth:`_sample_descriptor_loss`."""
        offsets_f = torch.cat([feats.pcd.lengths_f.new_zeros(1), feats.pcd.lengths_f.cumsum(0)])
        terms = []
        for b in range(batch.batch_size):
            f0, f1 = int(offsets_f[b]), int(offsets_f[b + 1])
            terms.append(self._sample_descriptor_loss(
                batch, b, feats.img.feats_f[b], feats.pcd.feats_f[f0:f1], feats.pcd.points_f[f0:f1],
                ground_truth.pixels[b], ground_truth.matches[b] if ground_truth.matches else None,
            ))
        return torch.stack(terms).mean()

    def _sample_descriptor_loss(
        self,
        batch: PairBatch,
        index: int,
        img_feats_f: Tensor,
        pcd_feats_f: Tensor,
        points_f: Tensor,
        geometry: FinePixelGeometry,
        matches: PointPixelMatches | None = None,
    ) -> Tensor:
        """One sample's term: img_feats_f (C, H_f, W_f), pcd_feats_f (N, C), points_f (N, 3); ``matches`` the
        coarse ground truth's, reused when found with this stage's thresholds."""
        if matches is None or not matches.found_with(self.distance_3d, self.distance_2d):
            matches = point_pixel_matches(batch, index, geometry, points_f, self.distance_3d, self.distance_2d)
        cells, point_ids, projected = matches.cells, matches.points, matches.projected
        if len(cells) > self.descriptor_correspondences:
            keep = torch.randperm(len(cells), device=cells.device)[: self.descriptor_correspondences]
            cells, point_ids = cells[keep], point_ids[keep]
        if not len(cells):
            return img_feats_f.sum() * 0.0 + pcd_feats_f.sum() * 0.0
        return correspondence_circle_loss(
            img_feats_f.flatten(1).T[cells], pcd_feats_f[point_ids], geometry.points_cloud[cells], geometry.pixels[cells],
            points_f[point_ids], projected[point_ids],
            self.distance_3d, self.distance_2d, self.descriptor_negative_3d, self.descriptor_negative_2d,
        )


@AXES["fine"].register("none")
class NoFine(FineStage):
    """No fine stage (matchers that need none, such as the oracle)."""

    def forward(self, batch: PairBatch, feats: PairFeatures, coarse: CoarseMatches | None) -> None:
        return None


@torch.no_grad()
def fine_diagnostics(assignment: LocalAssignment) -> dict[str, Tensor]:
    """How well the fine scores rank the GT point, against picking a real column at random.

    Returns:
        ``fine_gt_rows``: fraction of rows with a GT column; ``fine_top1``: fraction of those whose
        highest-scoring real column is the GT column; ``fine_top1_chance``: the same for a uniformly random real
        column (the mean of 1 / n' over those rows). NaN when no row has a GT column; empty without GT.
    """
    if assignment.gt_col is None:
        return {}
    num_cols = assignment.col_mask.shape[1]
    matched = assignment.gt_col < num_cols
    nan = assignment.scores.new_tensor(float("nan"))
    gt_rows = matched.to(assignment.scores.dtype).mean() if matched.numel() else nan
    if not bool(matched.any()):
        return {"fine_gt_rows": gt_rows, "fine_top1": nan, "fine_top1_chance": nan}
    best = assignment.scores.masked_fill(~assignment.col_mask[:, None, :], float("-inf")).argmax(dim=2)
    real_cols = assignment.col_mask.sum(dim=1, keepdim=True).expand_as(assignment.gt_col).to(assignment.scores.dtype)
    return {
        "fine_gt_rows": gt_rows,
        "fine_top1": (best == assignment.gt_col)[matched].to(assignment.scores.dtype).mean(),
        "fine_top1_chance": (1.0 / real_cols[matched]).mean(),
    }
