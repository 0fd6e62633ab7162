"""Rigid alignment of corresponding point sets."""

from __future__ import annotations

import torch
from torch import Tensor

from dmm_align.geometry.se3 import make_transform

__all__ = ["weighted_procrustes"]


def weighted_procrustes(src: Tensor, ref: Tensor, weights: Tensor | None = None, eps: float = 1e-8) -> Tensor:
    """Weighted Kabsch: the transform T minimizing sum_i w_i ||T src_i - ref_i||^2.

    Args:
        src: (*, N, 3) source points.
        ref: (*, N, 3) reference points.
        weights: (*, N) non-negative weights; uniform when None.
        eps: regularizer of the weight sum.

    Returns:
        (*, 4, 4) transform from src to ref.
    """
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    weights = weights / (weights.sum(-1, keepdim=True) + eps)
    src_mean = (weights[..., None] * src).sum(-2, keepdim=True)
    ref_mean = (weights[..., None] * ref).sum(-2, keepdim=True)
    src_c = src - src_mean
    ref_c = ref - ref_mean
    cov = (src_c * weights[..., None]).transpose(-1, -2) @ ref_c
    u, _, vh = torch.linalg.svd(cov)
    v = vh.transpose(-1, -2)
    sign = torch.sign(torch.linalg.det(v @ u.transpose(-1, -2)))
    diag = torch.ones(*sign.shape, 3, dtype=src.dtype, device=src.device)
    diag[..., 2] = sign
    rotation = v @ torch.diag_embed(diag) @ u.transpose(-1, -2)
    translation = ref_mean[..., 0, :] - (rotation @ src_mean[..., 0, :, None])[..., 0]
    return make_transform(rotation, translation)
