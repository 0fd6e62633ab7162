"""Coarse matching: patch tokens and point nodes, Fourier positions, self/cross attention, mutual top-k
patch pairs, and the overlap-aware circle loss (2D3D-MATR / GeoTransformer style)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.models.matching.losses import CircleMargins, circle_loss

__all__ = ["FourierEmbedding", "AttentionBlock", "CoarseMatching", "CoarseOutput", "overlap_circle_loss"]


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


class CoarseMatching(nn.Module):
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

    def forward(self, img_tokens: Tensor, img_coords: Tensor, pcd_tokens: Tensor, pcd_coords: Tensor) -> CoarseOutput:
        """Matches one sample.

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
