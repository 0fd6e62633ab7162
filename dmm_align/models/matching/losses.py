"""The circle losses shared by the coarse (patch) and fine (pixel-point) levels."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["CircleMargins", "circle_loss", "fine_circle_loss", "correspondence_circle_loss"]


@dataclass(frozen=True)
class CircleMargins:
    """Circle-loss margins m_p / m_n, optima o_p / o_n and log scale s (2D3D-MATR's and GeoTransformer's)."""

    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0


def circle_loss(
    distance: Tensor,
    positive: Tensor,
    negative: Tensor,
    positive_scale: Tensor | None = None,
    margins: CircleMargins = CircleMargins(),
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
        margins: m_p, m_n, o_p, o_n and s.

    Returns:
        A scalar (0, still attached to ``distance``, when there is no anchor).
    """
    large_negative = torch.finfo(distance.dtype).min / 16
    log_scale = margins.log_scale
    pos_weight = (distance - margins.positive_optimal).clamp_min(0.0).detach()
    if positive_scale is not None:
        pos_weight = pos_weight * positive_scale
    neg_weight = (margins.negative_optimal - distance).clamp_min(0.0).detach()
    pos_logit = torch.where(positive, log_scale * pos_weight * (distance - margins.positive_margin), large_negative)
    neg_logit = torch.where(negative, log_scale * neg_weight * (margins.negative_margin - distance), large_negative)
    sides = []
    for dim in (-1, -2):
        anchor = positive.any(dim) & negative.any(dim)
        per_anchor = F.softplus(torch.logsumexp(pos_logit, dim) + torch.logsumexp(neg_logit, dim)) / log_scale
        sides.append(torch.where(anchor, per_anchor, 0.0).sum() / anchor.sum().clamp_min(1))
    return (sides[0] + sides[1]) / 2


def fine_circle_loss(
    cosine: Tensor,
    positive: Tensor,
    negative: Tensor,
    margins: CircleMargins = CircleMargins(),
) -> Tensor:
    """Circle loss on the squared feature distance d = 2 - 2 cos of unit features (:func:`circle_loss`).

    Args:
        cosine: (P, m, n) cosine similarities.
        positive: (P, m, n) positive pairs.
        negative: (P, m, n) negative pairs.

    Returns:
        A scalar (0 when there is no anchor).
    """
    return circle_loss(2.0 - 2.0 * cosine, positive, negative, None, margins)


def correspondence_circle_loss(
    img_feats: Tensor,
    pcd_feats: Tensor,
    img_points: Tensor,
    img_pixels: Tensor,
    pcd_points: Tensor,
    pcd_pixels: Tensor,
    positive_radius_3d: float = 0.0375,
    positive_radius_2d: float = 8.0,
    negative_radius_3d: float = 0.1,
    negative_radius_2d: float = 12.0,
    margins: CircleMargins = CircleMargins(),
) -> Tensor:
    """2D3D-MATR's fine loss: a circle loss over M sampled GT pixel-point correspondences of one pair.

    Row i is a pixel, column j a point; every (i, j) of the M x M matrix is judged by geometry, so pixel i's
    negatives are the other sampled points anywhere in the scene. Positives lie within both positive radii,
    negatives beyond either negative radius; pairs in between are ignored. Features are compared as unit
    vectors, d = 2 - 2 cos.

    Args:
        img_feats: (M, C) fine features of the sampled pixels.
        pcd_feats: (M, C) fine features of their points.
        img_points: (M, 3) the pixels lifted with the query depth, in the cloud frame.
        img_pixels: (M, 2) the pixels (original resolution).
        pcd_points: (M, 3) the points (cloud frame).
        pcd_pixels: (M, 2) the points projected with the GT pose.
        margins: the circle loss's margins, optima and log scale.

    Returns:
        A scalar (0, attached, when there is no anchor).
    """
    dist_3d = torch.cdist(img_points, pcd_points)
    dist_2d = torch.cdist(img_pixels, pcd_pixels)
    positive = (dist_3d < positive_radius_3d) & (dist_2d < positive_radius_2d)
    negative = (dist_3d > negative_radius_3d) | (dist_2d > negative_radius_2d)
    cosine = F.normalize(img_feats, dim=-1) @ F.normalize(pcd_feats, dim=-1).T
    return fine_circle_loss(cosine, positive, negative, margins)
