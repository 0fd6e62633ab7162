"""The circle loss shared by the coarse (patch) and fine (pixel-point) levels."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["circle_loss"]


def circle_loss(
    distance: Tensor,
    positive: Tensor,
    negative: Tensor,
    positive_scale: Tensor | None = None,
    positive_margin: float = 0.1,
    negative_margin: float = 1.4,
    positive_optimal: float = 0.1,
    negative_optimal: float = 1.4,
    log_scale: float = 24.0,
) -> Tensor:
    """Circle loss over the last two dimensions, anchored on rows and on columns.

    Per anchor (a row or column with at least one positive and one negative):
    ``softplus(lse_p(s a_p (d_p - m_p)) + lse_n(s a_n (m_n - d_n))) / s`` with the detached weights
    ``a_p = w_p max(d_p - o_p, 0)`` and ``a_n = max(o_n - d_n, 0)``; the loss is the mean of the row-anchor
    mean and the column-anchor mean (GeoTransformer / 2D3D-MATR).

    Args:
        distance: (*, M, N) feature distances.
        positive: (*, M, N) positive pairs.
        negative: (*, M, N) negative pairs.
        positive_scale: (*, M, N) per-positive weights w_p (e.g. sqrt of the overlap); 1 when None.

    Returns:
        A scalar (0, still attached to ``distance``, when there is no anchor).
    """
    large_negative = torch.finfo(distance.dtype).min / 16
    pos_weight = (distance - positive_optimal).clamp_min(0.0).detach()
    if positive_scale is not None:
        pos_weight = pos_weight * positive_scale
    neg_weight = (negative_optimal - distance).clamp_min(0.0).detach()
    pos_logit = torch.where(positive, log_scale * pos_weight * (distance - positive_margin), large_negative)
    neg_logit = torch.where(negative, log_scale * neg_weight * (negative_margin - distance), large_negative)
    sides = []
    for dim in (-1, -2):
        anchor = positive.any(dim) & negative.any(dim)
        per_anchor = F.softplus(torch.logsumexp(pos_logit, dim) + torch.logsumexp(neg_logit, dim)) / log_scale
        sides.append(torch.where(anchor, per_anchor, 0.0).sum() / anchor.sum().clamp_min(1))
    return (sides[0] + sides[1]) / 2
