"""The coarse-to-fine matcher and its fine formulations as options of the ``matching`` axis.

Stages (per batch): (1) image patches and node patches; (2) coarse attention and patch pairs (mutual
top-k at inference, sampled GT pairs during training); (3) per patch pair, the small proper matrix of
that patch's fine pixels x that node's points, batched over pairs; (4) the formulation turns scores into
an assignment; (5) one extraction rule gives weighted correspondences for every formulation.
No dense all-pixels x all-points matrix is ever built.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from dmm_align.geometry import apply_transform, project
from dmm_align.models.base import Matching
from dmm_align.models.features import ImageFeatures, PointFeatures
from dmm_align.models.matching.coarse import CoarseMatching, overlap_circle_loss
from dmm_align.models.matching.formulations import (
    FineAssignment,
    FineFormulation,
    MutualTopK,
    PartialDS,
    PartialDSDustbin,
    RandomAssignment,
    StrictDS,
    extract_matches,
    topk_candidates,
)
from dmm_align.models.matching.losses import correspondence_circle_loss
from dmm_align.models.matching.patches import (
    FinePixelGeometry,
    fine_pixel_geometry,
    image_patches,
    local_ground_truth,
    patch_overlaps,
    pixel_point_correspondences,
    point_patches,
)
from dmm_align.models.point.ops import gather_padded
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, MatchingOutput, PairBatch, PatchPairs

__all__ = [
    "FineMatches",
    "fine_diagnostics",
    "strongest_per_sample",
    "CoarseToFineMatching",
    "MutualTopKMatching",
    "use_random_fine_stage",
    "StrictDSMatching",
    "PartialDSMatching",
    "PartialDSDustbinMatching",
    "RandomInPatchesMatching",
]


@dataclass(frozen=True)
class FineMatches:
    """The fine-level state of a batch, per candidate patch pair (P pairs, m pixels, n points each).

    Attributes:
        pair_batch: (P,) sample of each patch pair.
        pixels: (P, m, 2) original-resolution (x, y) of each row's pixel.
        point_index: (P, n) fine point index of each column, padded with N_f.
        points: (P, n, 3) column points in the cloud frame (padding: 0).
        col_mask: (P, n) real columns.
        img_feats: (P, m, C) fine pixel features.
        pcd_feats: (P, n, C) fine point features.
        scores: (P, m, n) the formulation's input logits.
        assignment: the formulation's output (log-assignment with dustbin mass, soft weights).
        gt_col: (P, m) GT column per row (n = none).
        gt_row: (P, n) GT row per column (m = none).
        topk_index: (P, m, k) each row's top-k candidate columns.
        topk_logits: (P, m, k) their logits.
        topk_weights: (P, m, k) their soft weights.
        dustbin: (P, m) each row's dustbin (unmatched) mass.
    """

    pair_batch: Tensor
    pixels: Tensor
    point_index: Tensor
    points: Tensor
    col_mask: Tensor
    img_feats: Tensor
    pcd_feats: Tensor
    scores: Tensor
    assignment: FineAssignment
    gt_col: Tensor
    gt_row: Tensor
    topk_index: Tensor
    topk_logits: Tensor
    topk_weights: Tensor
    dustbin: Tensor


@dataclass(frozen=True)
class _PatchPairSelection:
    batch: Tensor  # (P,)
    img_patch: Tensor  # (P,)
    node: Tensor  # (P,) global node index
    is_inlier: Tensor  # (P,) bool


class CoarseToFineMatching(Matching):
    """Coarse patch matching followed by a fine formulation inside each candidate patch pair.

    Args:
        coarse: the coarse matching module.
        formulation: the fine formulation.
        extraction_threshold: a row's best entry becomes a correspondence when its weight reaches this.
        reject_dustbin_rows: with a dustbin, a row whose dustbin mass exceeds its best entry gives no
            correspondence (:func:`extract_matches`).
        mutual_extraction: a row's best entry is kept only when the row is also its column's best row
            (:func:`extract_matches`).
        max_correspondences: when set, each sample keeps only its this many most confident correspondences
            (ties keep the earlier patch pair), so the pose solver sees the formulation's surest matches.
        rank_by_score: the cap ranks by each correspondence's fine score (``FineAssignment.scores``) instead of
            its weight. A transport plan normalises each patch pair on its own, so its weights rank the entries
            of one patch pair but not entries of different pairs; the scores share one scale across pairs.
            Mutual top-k (weight = cosine = score) and chance (scores = its random confidences) rank the same
            either way.
        cosine_scores: fine scores are cosine similarities (hard matching) instead of scaled dot products.
        num_candidates: k, each row's candidates exposed for refinement.
        distance_3d, distance_2d: ground-truth correspondence thresholds (metres, original pixels).
        gt_mutual: the fine GT assignment keeps only mutual nearest neighbours (one-to-one); by default
            every pixel takes its nearest point within the thresholds (:func:`local_ground_truth`).
        descriptor_correspondences: M; when > 0, training adds 2D3D-MATR's fine loss as the term
            ``fine_desc``: a circle loss over M GT pixel-point correspondences sampled over the whole pair
            (:func:`correspondence_circle_loss`), whose negatives lie anywhere in the scene. The formulation's
            own loss only sees the hard negatives inside each patch pair, from which the fine features learn
            slowly.
        descriptor_negative_3d, descriptor_negative_2d: its negative radii (metres, original pixels).
    """

    def __init__(
        self,
        coarse: CoarseMatching,
        formulation: FineFormulation,
        extraction_threshold: float,
        reject_dustbin_rows: bool = True,
        mutual_extraction: bool = False,
        max_correspondences: int | None = None,
        rank_by_score: bool = False,
        cosine_scores: bool = False,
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
        if max_correspondences is not None and max_correspondences < 1:
            raise ValueError(f"max_correspondences must be >= 1 or null, got {max_correspondences}")
        self.coarse = coarse
        self.formulation = formulation
        self.extraction_threshold = extraction_threshold
        self.reject_dustbin_rows = reject_dustbin_rows
        self.mutual_extraction = mutual_extraction
        self.max_correspondences = max_correspondences
        self.rank_by_score = rank_by_score
        self.cosine_scores = cosine_scores
        self.num_candidates = num_candidates
        self.distance_3d = distance_3d
        self.distance_2d = distance_2d
        self.gt_mutual = gt_mutual
        self.descriptor_correspondences = descriptor_correspondences
        self.descriptor_negative_3d = descriptor_negative_3d
        self.descriptor_negative_2d = descriptor_negative_2d

    def _fine_scores(self, img_f: Tensor, pcd_f: Tensor) -> Tensor:
        if self.cosine_scores:
            return F.normalize(img_f, dim=-1) @ F.normalize(pcd_f, dim=-1).transpose(1, 2)
        return img_f @ pcd_f.transpose(1, 2) / img_f.shape[-1] ** 0.5

    def forward(self, batch: PairBatch, img_feats: ImageFeatures, pcd_feats: PointFeatures) -> MatchingOutput:
        if img_feats is None or pcd_feats is None:
            raise ValueError("coarse-to-fine matching needs image and point features (image_backbone / point_backbone)")
        patches = image_patches(img_feats, tuple(batch.image.shape[-2:]), self.coarse.patch_size)
        node_patches = point_patches(
            pcd_feats, self.coarse.patch_points, self.coarse.min_patch_points, pcd_feats.pyramid.radii[-1] * 2
        )
        img_tokens = F.adaptive_avg_pool2d(img_feats.feats_c, patches.grid).flatten(2).transpose(1, 2)  # (B, M_p, C)
        height, width = batch.image.shape[-2:]
        norm = torch.tensor([width - 1, height - 1], device=patches.centers_net.device, dtype=patches.centers_net.dtype)
        img_coords = patches.centers_net / norm * 2 - 1
        offsets_c = torch.cat([pcd_feats.lengths_c.new_zeros(1), pcd_feats.lengths_c.cumsum(0)])
        offsets_f = torch.cat([pcd_feats.lengths_f.new_zeros(1), pcd_feats.lengths_f.cumsum(0)])
        geometries = [fine_pixel_geometry(batch, b, patches) for b in range(batch.batch_size)]

        coarse_losses, descriptor_losses, selections = [], [], []
        for b in range(batch.batch_size):
            c0, c1 = int(offsets_c[b]), int(offsets_c[b + 1])
            f0, f1 = int(offsets_f[b]), int(offsets_f[b + 1])
            nodes = pcd_feats.points_c[c0:c1]
            out = self.coarse(img_tokens[b], img_coords, pcd_feats.feats_c[c0:c1], nodes - nodes.mean(0))
            node_valid = node_patches.node_valid[c0:c1]
            local_node = torch.where(node_patches.node_of_point[f0:f1] >= 0, node_patches.node_of_point[f0:f1] - c0, -1)
            gt = patch_overlaps(
                batch, b, patches, geometries[b], pcd_feats.points_f[f0:f1], local_node, c1 - c0,
                self.distance_3d, self.distance_2d,
            )
            gt_dense = torch.zeros_like(out.similarity, dtype=torch.bool)
            gt_dense[gt.img_patch, gt.node] = True
            if self.training:
                coarse_losses.append(overlap_circle_loss(out.similarity, gt.img_patch, gt.node, gt.overlap, node_valid))
                if self.descriptor_correspondences:
                    descriptor_losses.append(self._descriptor_loss(
                        batch, b, img_feats.feats_f[b], pcd_feats.feats_f[f0:f1], pcd_feats.points_f[f0:f1], geometries[b]
                    ))
                keep = node_valid[gt.node] & (gt.overlap > self.coarse.train_min_overlap)
                order = torch.randperm(int(keep.sum()), device=keep.device)[: self.coarse.max_train_pairs]
                img_patch, node = gt.img_patch[keep][order], gt.node[keep][order]
            else:
                img_patch, node = self.coarse.select(out.similarity, node_valid)
            selections.append(
                _PatchPairSelection(torch.full_like(node, b), img_patch, node + c0, gt_dense[img_patch, node])
            )
        selection = _PatchPairSelection(*(torch.cat([getattr(s, f) for s in selections]) for f in ("batch", "img_patch", "node", "is_inlier")))
        fine = self._fine(batch, img_feats, pcd_feats, patches, node_patches.index, geometries, selection)
        losses = {}
        if self.training:
            losses["coarse"] = torch.stack(coarse_losses).mean()
            losses["fine"] = self.formulation.loss(fine.assignment, fine.gt_col, fine.gt_row)
            if descriptor_losses:
                losses["fine_desc"] = torch.stack(descriptor_losses).mean()
        patch_pairs = PatchPairs(selection.img_patch, selection.node, selection.batch, selection.is_inlier)
        return MatchingOutput(self._extract(fine, pcd_feats), patch_pairs, losses, fine, fine_diagnostics(fine))

    def _descriptor_loss(
        self,
        batch: PairBatch,
        index: int,
        img_feats_f: Tensor,
        pcd_feats_f: Tensor,
        points_f: Tensor,
        geometry: FinePixelGeometry,
    ) -> Tensor:
        """The ``fine_desc`` term of one sample: img_feats_f (C, H_f, W_f), pcd_feats_f (N, C), points_f (N, 3)."""
        projected, _ = project(apply_transform(points_f, batch.cloud_to_image[index]), batch.intrinsics[index])
        cells, point_ids = pixel_point_correspondences(geometry, points_f, projected, self.distance_3d, self.distance_2d)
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

    def _fine(self, batch, img_feats, pcd_feats, patches, node_index, geometries, selection) -> FineMatches:
        rows = patches.fine_index[selection.img_patch]  # (P, m)
        feats_f = img_feats.feats_f.flatten(2).transpose(1, 2)  # (B, H_f W_f, C)
        img_f = feats_f[selection.batch[:, None], rows]  # (P, m, C)
        point_index = node_index[selection.node]  # (P, n)
        col_mask = point_index < pcd_feats.points_f.shape[0]
        pcd_f = gather_padded(pcd_feats.feats_f, point_index)
        points = gather_padded(pcd_feats.points_f, point_index)
        scores = self._fine_scores(img_f, pcd_f)
        row_mask = torch.ones(rows.shape, dtype=torch.bool, device=rows.device)
        assignment = self.formulation(scores, row_mask, col_mask)
        with torch.no_grad():
            pixels = torch.stack([g.pixels for g in geometries])[selection.batch[:, None], rows]
            lifted = torch.stack([g.points_cloud for g in geometries])[selection.batch[:, None], rows]
            valid = torch.stack([g.valid for g in geometries])[selection.batch[:, None], rows]
            cam = apply_transform(points, batch.cloud_to_image[selection.batch])
            projected, _ = project(cam, batch.intrinsics[selection.batch])
            gt_col, gt_row = local_ground_truth(
                pixels, lifted, valid, points, projected, col_mask, self.distance_3d, self.distance_2d,
                self.gt_mutual,
            )
        k = min(self.num_candidates, scores.shape[-1])
        topk_index, topk_logits, topk_weights, dustbin = topk_candidates(assignment, scores, k)
        return FineMatches(
            selection.batch, pixels, point_index, points, col_mask, img_f, pcd_f, scores, assignment,
            gt_col, gt_row, topk_index, topk_logits, topk_weights, dustbin,
        )

    def _extract(self, fine: FineMatches, pcd_feats: PointFeatures) -> Correspondences:
        row, col, pair, weight = extract_matches(
            fine.assignment, self.extraction_threshold, self.reject_dustbin_rows, self.mutual_extraction
        )
        if self.max_correspondences is not None:
            confidence = weight.detach()
            if self.rank_by_score:
                if fine.assignment.scores is None:
                    raise ValueError("rank_by_score needs the formulation's scores in FineAssignment.scores")
                confidence = fine.assignment.scores.detach()[pair, row, col]
            keep = strongest_per_sample(confidence, fine.pair_batch[pair], self.max_correspondences)
            row, col, pair, weight = row[keep], col[keep], pair[keep], weight[keep]
        return Correspondences(
            pixels=fine.pixels[pair, row],
            points=fine.points[pair, col],
            weights=weight,
            batch_index=fine.pair_batch[pair],
        )


def strongest_per_sample(weights: Tensor, batch_index: Tensor, k: int) -> Tensor:
    """Which entries are among their sample's k highest weights.

    Args:
        weights: (K,) weights.
        batch_index: (K,) sample of each entry.
        k: entries kept per sample.

    Returns:
        (K,) bool mask; among equal weights the earlier entries are kept.

    Example:
        >>> strongest_per_sample(torch.tensor([0.1, 0.9, 0.5, 0.7]), torch.tensor([0, 0, 0, 1]), 2).tolist()
        [False, True, True, True]
    """
    order = torch.argsort(weights, descending=True, stable=True)
    order = order[torch.argsort(batch_index[order], stable=True)]  # by sample, then by weight
    sorted_batch = batch_index[order]
    counts = torch.bincount(sorted_batch)
    starts = counts.cumsum(0) - counts
    rank = torch.arange(order.shape[0], device=weights.device) - starts[sorted_batch]
    keep = torch.zeros_like(weights, dtype=torch.bool)
    keep[order[rank < k]] = True
    return keep


def use_random_fine_stage(matching: Matching, seed: int) -> None:
    """Swaps a coarse-to-fine matching's fine formulation for a random point of the patch per pixel.

    The coarse stage, the extraction (threshold, per-sample cap) and everything downstream stay as they are,
    so what remains is chance on that coarse stage: the baseline against which the fine stage is judged.

    Raises:
        TypeError: when ``matching`` has no fine stage.
    """
    if not isinstance(matching, CoarseToFineMatching):
        raise TypeError(f"fine_chance needs a coarse-to-fine matching, got {type(matching).__name__}")
    matching.formulation = RandomAssignment(seed=seed)


@torch.no_grad()
def fine_diagnostics(fine: FineMatches) -> dict[str, Tensor]:
    """How well the fine scores rank the GT point, against picking a real column at random.

    Returns:
        ``fine_gt_rows``: fraction of rows with a GT column; ``fine_top1``: fraction of those whose
        highest-scoring real column is the GT column; ``fine_top1_chance``: the same for a uniformly random real
        column (the mean of 1 / n' over those rows). NaN when no row has a GT column.
    """
    num_cols = fine.col_mask.shape[1]
    matched = fine.gt_col < num_cols
    nan = fine.scores.new_tensor(float("nan"))
    gt_rows = matched.to(fine.scores.dtype).mean() if matched.numel() else nan
    if not bool(matched.any()):
        return {"fine_gt_rows": gt_rows, "fine_top1": nan, "fine_top1_chance": nan}
    best = fine.scores.masked_fill(~fine.col_mask[:, None, :], float("-inf")).argmax(dim=2)
    real_cols = fine.col_mask.sum(dim=1, keepdim=True).expand_as(fine.gt_col).to(fine.scores.dtype)
    return {
        "fine_gt_rows": gt_rows,
        "fine_top1": (best == fine.gt_col)[matched].to(fine.scores.dtype).mean(),
        "fine_top1_chance": (1.0 / real_cols[matched]).mean(),
    }


@AXES["matching"].register("mutual_topk")
class MutualTopKMatching(CoarseToFineMatching):
    """2D3D-MATR-style hard matching: mutual top-k on fine cosine similarity, circle-loss trained.

    ``extraction_threshold`` is the minimal cosine of a mutual match (the same key as the other formulations'
    minimal weight, so one override changes every preset's extraction).
    """

    def __init__(self, coarse: CoarseMatching, k: int = 1, extraction_threshold: float = 0.75, **kwargs) -> None:
        super().__init__(coarse, MutualTopK(k=k, threshold=extraction_threshold),
                         extraction_threshold=extraction_threshold, cosine_scores=True, **kwargs)

    @property
    def extraction_threshold(self) -> float:
        """The minimal cosine of a mutual match, held by the formulation (chance keeps the value it replaces)."""
        if isinstance(self.formulation, MutualTopK):
            return self.formulation.threshold
        return self._extraction_threshold

    @extraction_threshold.setter
    def extraction_threshold(self, value: float) -> None:
        self._extraction_threshold = value
        if isinstance(self.formulation, MutualTopK):
            self.formulation.threshold = value


@AXES["matching"].register("strict_ds")
class StrictDSMatching(CoarseToFineMatching):
    """Strict doubly stochastic: balanced log-space Sinkhorn, no dustbin."""

    def __init__(
        self, coarse: CoarseMatching, iterations: int = 100, temperature: float = 1.0,
        extraction_threshold: float = 0.1, **kwargs,
    ) -> None:
        super().__init__(coarse, StrictDS(iterations, temperature), extraction_threshold, **kwargs)


@AXES["matching"].register("partial_ds")
class PartialDSMatching(CoarseToFineMatching):
    """Partial doubly stochastic: row and column marginals <= 1, a learned total mass, no dustbin."""

    def __init__(
        self, coarse: CoarseMatching, iterations: int = 100, temperature: float = 1.0, init_mass: float = 0.5,
        extraction_threshold: float = 0.1, **kwargs,
    ) -> None:
        super().__init__(coarse, PartialDS(iterations, temperature, init_mass), extraction_threshold, **kwargs)


@AXES["matching"].register("partial_ds_dustbin")
class PartialDSDustbinMatching(CoarseToFineMatching):
    """Partial doubly stochastic with a learnable SuperGlue-style dustbin row and column."""

    def __init__(
        self, coarse: CoarseMatching, iterations: int = 100, init_alpha: float = 1.0, temperature: float = 1.0,
        extraction_threshold: float = 0.1, **kwargs,
    ) -> None:
        formulation = PartialDSDustbin(iterations, init_alpha, temperature)
        super().__init__(coarse, formulation, extraction_threshold, **kwargs)


@AXES["matching"].register("random_in_patches")
class RandomInPatchesMatching(CoarseToFineMatching):
    """Chance at the fine level: each row of a candidate patch pair takes a random point of that patch.

    Its weights are uniform in (0, 1], so ``extraction_threshold`` 0 keeps every row.
    """

    def __init__(self, coarse: CoarseMatching, seed: int = 0, extraction_threshold: float = 0.0, **kwargs) -> None:
        super().__init__(coarse, RandomAssignment(seed=seed), extraction_threshold, **kwargs)
