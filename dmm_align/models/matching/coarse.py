"""The coarse stage: patch tokens and point nodes, Fourier positions, self/cross attention, mutual top-k
patch pairs, their ground truth and the overlap-aware circle loss (2D3D-MATR / GeoTransformer style)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.models.base import CoarseStage
from dmm_align.models.features import PairFeatures, PointFeatures
from dmm_align.models.matching.losses import CircleMargins, circle_loss
from dmm_align.models.matching.patches import (
    FinePixelGeometry,
    ImagePatches,
    PatchOverlaps,
    PointPatches,
    PointPixelMatches,
    fine_pixel_geometry,
    image_patches,
    patch_overlaps,
    point_patches,
    point_pixel_matches,
)
from dmm_align.registry import AXES
from dmm_align.types import PairBatch, PatchPairs

__all__ = [
    "FourierEmbedding",
    "AttentionBlock",
    "CoarseOutput",
    "PatchGroundTruth",
    "CoarseMatches",
    "CoarseMatching",
    "NoCoarse",
    "overlap_circle_loss",
]


class FourierEmbedding(nn.Module):
    """Fourier features of coordinates followed by an MLP: (*, D) -> (*, out_dim).

    Args:
        in_dim: coordinate dimension (2 for pixels, 3 for points).
        num_frequencies: frequencies 2^0 .. 2^(F-1) (times pi).
        out_dim: embedding width.
    """

    def __init__(self, in_dim: int, num_frequencies: int, out_dim: int) -> None:
        super().__init__()
        self.register_buffer("frequencies", math.pi * 2.0 ** torch.arange(num_frequencies), persistent=False)
        self.mlp = nn.Sequential(
            nn.Linear(in_dim * (2 * num_frequencies + 1), out_dim), nn.LeakyReLU(0.1), nn.Linear(out_dim, out_dim)
        )

    def forward(self, coords: Tensor) -> Tensor:
        angles = coords[..., None] * self.frequencies  # (*, D, F)
        feats = torch.cat([coords, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)
        return self.mlp(feats)


class AttentionBlock(nn.Module):
    """Self attention on each side, then cross attention both ways, each with a residual FFN.

    Args:
        dim: token width.
        num_heads: attention heads.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.img_self = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.pcd_self = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.img_cross = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.pcd_cross = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(4)])
        self.img_ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.pcd_ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))

    def forward(self, img: Tensor, pcd: Tensor) -> tuple[Tensor, Tensor]:
        """img (1, M, C), pcd (1, N, C) -> updated (img, pcd)."""
        img = self.norms[0](img + self.img_self(img, img, img, need_weights=False)[0])
        pcd = self.norms[1](pcd + self.pcd_self(pcd, pcd, pcd, need_weights=False)[0])
        img_x = self.img_cross(img, pcd, pcd, need_weights=False)[0]
        pcd_x = self.pcd_cross(pcd, img, img, need_weights=False)[0]
        img = self.norms[2](img + img_x)
        pcd = self.norms[3](pcd + pcd_x)
        return img + self.img_ffn(img), pcd + self.pcd_ffn(pcd)


@dataclass(frozen=True)
class CoarseOutput:
    """Coarse tokens of one sample after the attention blocks (unit-norm).

    Attributes:
        img_tokens: (M_p, C) image patch descriptors.
        pcd_tokens: (N_c, C) node descriptors.
        similarity: (M_p, N_c) cosine similarity.
    """

    img_tokens: Tensor
    pcd_tokens: Tensor
    similarity: Tensor


@dataclass(frozen=True)
class PatchGroundTruth:
    """Ground truth of the coarse level, per sample (from the query depth and the GT pose).

    Attributes:
        pixels: per sample, its fine pixels lifted into the cloud frame.
        overlaps: per sample, its GT patch pairs and their overlap ratios (:func:`patch_overlaps`).
        matches: per sample, the GT point-pixel correspondences the overlaps were counted from (the fine
            descriptor loss reads them too); empty when not kept.
    """

    pixels: tuple[FinePixelGeometry, ...]
    overlaps: tuple[PatchOverlaps, ...]
    matches: tuple[PointPixelMatches, ...] = ()


@dataclass(frozen=True)
class CoarseMatches:
    """What the coarse stage returns for a batch.

    Attributes:
        img_patches: the image patch grid (shared by the batch).
        node_patches: the node patches, packed over the samples.
        pairs: the candidate patch pairs (P): mutual top-k at inference, sampled GT pairs in training;
            ``is_inlier`` says whether a pair is among the GT patch pairs of :func:`patch_overlaps` (None
            without ground truth). PIR reads the fine stage's in-pair definition instead.
        ground_truth: the coarse ground truth, None when the batch has none.
        losses: named, unweighted loss terms (``coarse`` in training).
    """

    img_patches: ImagePatches
    node_patches: PointPatches
    pairs: PatchPairs
    ground_truth: PatchGroundTruth | None
    losses: dict[str, Tensor]


@AXES["coarse"].register("patch_attention")
class CoarseMatching(CoarseStage):
    """Patch-level matching between image patches and point nodes.

    Args:
        img_dim: width of the image backbone's coarse features.
        pcd_dim: width of the point backbone's coarse features.
        hidden_dim: attention width.
        num_heads: attention heads.
        num_blocks: (self, cross) attention blocks.
        num_frequencies: Fourier frequencies of the positional embeddings.
        patch_size: image patch side in network pixels.
        patch_points: points per node patch (2D3D-MATR: 128).
        min_patch_points: nodes with at most this many points are dropped (2D3D-MATR: 5).
        topk: mutual top-k (2D3D-MATR: 3 on 7-Scenes).
        threshold: cosine similarity a selected pair needs (2D3D-MATR: 0.75 on 7-Scenes... on distances).
        fallback_pairs: when mutual top-k gives fewer pairs, the best this many by similarity (2D3D-MATR: 96).
        max_train_pairs: GT patch pairs sampled for the fine stage during training.
        train_min_overlap: only GT patch pairs whose overlap ratio exceeds this are sampled for the fine
            stage (GeoTransformer's target generator: 0.1). At 0 every touching pair qualifies, and most rows
            of a barely overlapping pair have no GT point, so the fine loss sees few positives.
        distance_3d, distance_2d: a fine pixel and a fine point correspond within these (metres, original
            pixels; the protocol's 3.75 cm / 8 px).
        max_depth: query depths beyond this are invalid (metres).
    """

    def __init__(
        self,
        img_dim: int,
        pcd_dim: int,
        hidden_dim: int = 256,
        num_heads: int = 4,
        num_blocks: int = 3,
        num_frequencies: int = 6,
        patch_size: int = 20,
        patch_points: int = 128,
        min_patch_points: int = 5,
        topk: int = 3,
        threshold: float = 0.2,
        fallback_pairs: int = 96,
        max_train_pairs: int = 128,
        train_min_overlap: float = 0.0,
        distance_3d: float = 0.0375,
        distance_2d: float = 8.0,
        max_depth: float = 6.0,
    ) -> None:
        super().__init__()
        self.img_in = nn.Linear(img_dim, hidden_dim)
        self.pcd_in = nn.Linear(pcd_dim, hidden_dim)
        self.img_pos = FourierEmbedding(2, num_frequencies, hidden_dim)
        self.pcd_pos = FourierEmbedding(3, num_frequencies, hidden_dim)
        self.blocks = nn.ModuleList([AttentionBlock(hidden_dim, num_heads) for _ in range(num_blocks)])
        self.img_out = nn.Linear(hidden_dim, hidden_dim)
        self.pcd_out = nn.Linear(hidden_dim, hidden_dim)
        self.patch_size = patch_size
        self.patch_points = patch_points
        self.min_patch_points = min_patch_points
        self.topk = topk
        self.threshold = threshold
        self.fallback_pairs = fallback_pairs
        self.max_train_pairs = max_train_pairs
        if not 0.0 <= train_min_overlap < 1.0:
            raise ValueError(f"train_min_overlap must be in [0, 1), got {train_min_overlap}")
        self.train_min_overlap = train_min_overlap
        self.distance_3d = distance_3d
        self.distance_2d = distance_2d
        self.max_depth = max_depth

    def forward(self, batch: PairBatch, feats: PairFeatures) -> CoarseMatches:
        """Candidate patch pairs of a batch, with their ground truth and the coarse loss when the batch has GT.

        Raises:
            ValueError: without image or point features, or in training without ground truth.
        """
        if feats.img is None or feats.pcd is None:
            raise ValueError("the coarse stage needs image and point features (image_backbone / point_backbone)")
        if self.training and not batch.has_ground_truth:
            raise ValueError("training the coarse stage needs query depth and GT poses in the batch")
        pcd_feats = feats.pcd
        img_patches = image_patches(feats.img, tuple(batch.image.shape[-2:]), self.patch_size)
        node_patches = point_patches(pcd_feats, self.patch_points, self.min_patch_points, pcd_feats.pyramid.radii[-1] * 2)
        img_tokens = F.adaptive_avg_pool2d(feats.img.feats_c, img_patches.grid).flatten(2).transpose(1, 2)  # (B, M_p, C)
        img_coords = self._normalized_centers(img_patches, tuple(batch.image.shape[-2:]))
        offsets_c = torch.cat([pcd_feats.lengths_c.new_zeros(1), pcd_feats.lengths_c.cumsum(0)])
        ground_truth = self.ground_truth(batch, pcd_feats, img_patches, node_patches) if batch.has_ground_truth else None
        losses, selected = [], []
        for b in range(batch.batch_size):
            c0, c1 = int(offsets_c[b]), int(offsets_c[b + 1])
            nodes = pcd_feats.points_c[c0:c1]
            out = self.attend(img_tokens[b], img_coords, pcd_feats.feats_c[c0:c1], nodes - nodes.mean(0))
            node_valid = node_patches.node_valid[c0:c1]
            gt = None if ground_truth is None else ground_truth.overlaps[b]
            if self.training:
                losses.append(overlap_circle_loss(out.similarity, gt.img_patch, gt.node, gt.overlap, node_valid))
                img_patch, node = self._sample_training_pairs(gt, node_valid)
            else:
                img_patch, node = self.select(out.similarity, node_valid)
            is_inlier = None if gt is None else _gt_membership(gt, out.similarity.shape)[img_patch, node]
            selected.append(PatchPairs(img_patch, node + c0, torch.full_like(node, b), is_inlier))
        pairs = PatchPairs(
            torch.cat([p.img_patch_index for p in selected]),
            torch.cat([p.pcd_node_index for p in selected]),
            torch.cat([p.batch_index for p in selected]),
            None if ground_truth is None else torch.cat([p.is_inlier for p in selected]),
        )
        coarse_losses = {"coarse": torch.stack(losses).mean()} if self.training else {}
        return CoarseMatches(img_patches, node_patches, pairs, ground_truth, coarse_losses)

    @staticmethod
    def _normalized_centers(img_patches: ImagePatches, image_hw: tuple[int, int]) -> Tensor:
        """(M_p, 2) patch centres in [-1, 1]."""
        height, width = image_hw
        centers = img_patches.centers_net
        norm = torch.tensor([width - 1, height - 1], device=centers.device, dtype=centers.dtype)
        return centers / norm * 2 - 1

    def _sample_training_pairs(self, gt: PatchOverlaps, node_valid: Tensor) -> tuple[Tensor, Tensor]:
        """Up to ``max_train_pairs`` random GT pairs above ``train_min_overlap`` (the fine stage's training pairs)."""
        keep = node_valid[gt.node] & (gt.overlap > self.train_min_overlap)
        order = torch.randperm(int(keep.sum()), device=keep.device)[: self.max_train_pairs]
        return gt.img_patch[keep][order], gt.node[keep][order]

    @torch.no_grad()
    def ground_truth(
        self, batch: PairBatch, pcd_feats: PointFeatures, img_patches: ImagePatches, node_patches: PointPatches
    ) -> PatchGroundTruth:
        """Each sample's fine pixels lifted with the query depth, and its GT patch pairs."""
        offsets_c = torch.cat([pcd_feats.lengths_c.new_zeros(1), pcd_feats.lengths_c.cumsum(0)])
        offsets_f = torch.cat([pcd_feats.lengths_f.new_zeros(1), pcd_feats.lengths_f.cumsum(0)])
        pixels = tuple(fine_pixel_geometry(batch, b, img_patches, self.max_depth) for b in range(batch.batch_size))
        overlaps, matches = [], []
        for b in range(batch.batch_size):
            c0, c1 = int(offsets_c[b]), int(offsets_c[b + 1])
            f0, f1 = int(offsets_f[b]), int(offsets_f[b + 1])
            node_of_point = node_patches.node_of_point[f0:f1]
            local_node = torch.where(node_of_point >= 0, node_of_point - c0, -1)
            points_f = pcd_feats.points_f[f0:f1]
            matches.append(point_pixel_matches(batch, b, pixels[b], points_f, self.distance_3d, self.distance_2d))
            overlaps.append(patch_overlaps(
                batch, b, img_patches, pixels[b], points_f, local_node, c1 - c0,
                self.distance_3d, self.distance_2d, matches[-1],
            ))
        return PatchGroundTruth(pixels, tuple(overlaps), tuple(matches))

    def attend(self, img_tokens: Tensor, img_coords: Tensor, pcd_tokens: Tensor, pcd_coords: Tensor) -> CoarseOutput:
        """Matches one sample's tokens.

        Args:
            img_tokens: (M_p, C_i) patch features.
            img_coords: (M_p, 2) patch centres, normalized to [-1, 1].
            pcd_tokens: (N_c, C_p) node features.
            pcd_coords: (N_c, 3) node positions, centred (metres).
        """
        img = (self.img_in(img_tokens) + self.img_pos(img_coords))[None]
        pcd = (self.pcd_in(pcd_tokens) + self.pcd_pos(pcd_coords))[None]
        for block in self.blocks:
            img, pcd = block(img, pcd)
        img = F.normalize(self.img_out(img[0]), dim=-1)
        pcd = F.normalize(self.pcd_out(pcd[0]), dim=-1)
        return CoarseOutput(img, pcd, img @ pcd.T)

    @torch.no_grad()
    def select(self, similarity: Tensor, node_valid: Tensor) -> tuple[Tensor, Tensor]:
        """Mutual top-k patch pairs above the threshold, or the best ``fallback_pairs`` when too few.

        Args:
            similarity: (M_p, N_c).
            node_valid: (N_c,) usable nodes.

        Returns:
            (img_patch (P,), node (P,)) selected pairs.
        """
        sim = similarity.masked_fill(~node_valid[None], -2.0)
        k_img = min(self.topk, sim.shape[1])
        k_pcd = min(self.topk, sim.shape[0])
        row_top = torch.zeros_like(sim, dtype=torch.bool).scatter_(1, sim.topk(k_img, dim=1).indices, True)
        col_top = torch.zeros_like(sim, dtype=torch.bool).scatter_(0, sim.topk(k_pcd, dim=0).indices, True)
        selected = row_top & col_top & (sim >= self.threshold) & node_valid[None]
        if int(selected.sum()) < self.fallback_pairs:
            flat = sim.flatten()
            best = flat.topk(min(self.fallback_pairs, int((flat > -2.0).sum()))).indices
            selected = torch.zeros_like(flat, dtype=torch.bool).scatter_(0, best, True).view_as(sim)
        img_patch, node = torch.nonzero(selected, as_tuple=True)
        return img_patch, node


def _gt_membership(gt: PatchOverlaps, shape: torch.Size) -> Tensor:
    """(M_p, N_c) bool: the sample's GT patch pairs as a dense mask."""
    dense = torch.zeros(shape, dtype=torch.bool, device=gt.node.device)
    dense[gt.img_patch, gt.node] = True
    return dense


@AXES["coarse"].register("none")
class NoCoarse(CoarseStage):
    """No coarse stage (matchers that need none, such as the oracle)."""

    def forward(self, batch: PairBatch, feats: PairFeatures) -> None:
        return None


def overlap_circle_loss(
    similarity: Tensor,
    gt_img_patch: Tensor,
    gt_node: Tensor,
    gt_overlap: Tensor,
    node_valid: Tensor,
    margins: CircleMargins = CircleMargins(),
    positive_overlap: float = 0.1,
) -> Tensor:
    """GeoTransformer's overlap-aware circle loss on patch descriptor distances (:func:`circle_loss`).

    Distances are ``sqrt(2 - 2 cos)`` of unit descriptors. Positives are GT pairs with overlap above
    ``positive_overlap``, weighted by sqrt(overlap); negatives are pairs with no overlap.

    Args:
        similarity: (M_p, N_c) cosine similarity.
        gt_img_patch, gt_node, gt_overlap: (G,) the sample's GT patch pairs.
        node_valid: (N_c,) usable nodes.
    """
    distance = torch.sqrt((2.0 - 2.0 * similarity).clamp(min=1e-8))
    overlap = torch.zeros_like(similarity)
    overlap[gt_img_patch, gt_node] = gt_overlap.to(similarity.dtype)
    positive = (overlap > positive_overlap) & node_valid[None]
    negative = (overlap == 0) & node_valid[None]
    return circle_loss(distance, positive, negative, torch.sqrt(overlap), margins)
