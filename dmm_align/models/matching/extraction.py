"""The extraction stage: the local assignment's top-k slice -> weighted correspondences.

It reads the slice (each pixel's candidates, their weights and its dustbin mass), not the formulation's full
plan, so what the loop's refinement changes is what the hinge and the pose solver see.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dmm_align.models.base import Extraction
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, PairBatch

__all__ = ["BestPerRow", "strongest_per_sample", "slice_best_rows"]


@AXES["extraction"].register("best_per_row")
class BestPerRow(Extraction):
    """Each real row's best candidate becomes a correspondence when its weight is high enough.

    A row's best candidate (the first of its top-k slice) is kept when it is a real entry, its weight is
    > 0 and >= ``threshold``, with a dustbin and ``reject_dustbin_rows`` it beats the row's dustbin mass
    and, with ``mutual``, the row is also its column's best row (SuperGlue's
    mutual check, on the plan with the slice written over it). The weight stays differentiable.

    Args:
        threshold: minimal weight (for mutual top-k, whose weight is the cosine, the minimal cosine).
        reject_dustbin_rows: with a dustbin, drop rows whose dustbin mass exceeds their best entry. Off, the
            dustbin still lowers the weights it takes mass from, so a ranking by weight keeps the rows it
            claims least.
        mutual: keep only mutual best entries, at most one row per column. A transport plan whose rows
            outnumber its columns spreads a point's mass over several pixels; the mutual check keeps the
            pixel that point is surest of. Hard mutual formulations (mutual top-1) are unchanged by it.
        max_correspondences: when set, each sample keeps only its this many most confident correspondences
            (ties keep the earlier patch pair), so the pose solver sees the formulation's surest matches.
        rank_by_score: the cap ranks by each correspondence's fine score instead of its weight. A transport
            plan normalises each patch pair on its own, so its weights rank the entries of one patch pair but
            not entries of different pairs; the scores share one scale across pairs. Mutual top-k (weight =
            cosine = score) and chance (scores = its random confidences) rank the same either way.
    """

    def __init__(
        self,
        threshold: float = 0.1,
        reject_dustbin_rows: bool = True,
        mutual: bool = False,
        max_correspondences: int | None = None,
        rank_by_score: bool = False,
    ) -> None:
        super().__init__()
        if max_correspondences is not None and max_correspondences < 1:
            raise ValueError(f"max_correspondences must be >= 1 or null, got {max_correspondences}")
        self.threshold = threshold
        self.reject_dustbin_rows = reject_dustbin_rows
        self.mutual = mutual
        self.max_correspondences = max_correspondences
        self.rank_by_score = rank_by_score

    def extra_repr(self) -> str:
        return (
            f"threshold={self.threshold:g}, reject_dustbin_rows={self.reject_dustbin_rows}, mutual={self.mutual}, "
            f"max_correspondences={self.max_correspondences}, rank_by_score={self.rank_by_score}"
        )

    def forward(self, assignment: LocalAssignment | None, batch: PairBatch) -> Correspondences:
        if assignment is None:
            raise ValueError("extraction best_per_row needs a fine stage's local assignment")
        pair, row, weight, score = slice_best_rows(
            assignment, self.threshold, self.reject_dustbin_rows and assignment.plan.has_dustbin, self.mutual
        )
        col = assignment.topk_index[pair, row, 0]
        if self.max_correspondences is not None:
            confidence = score if self.rank_by_score else weight.detach()
            keep = strongest_per_sample(confidence, assignment.pair_batch[pair], self.max_correspondences)
            pair, row, col, weight = pair[keep], row[keep], col[keep], weight[keep]
        return Correspondences(
            pixels=assignment.pixels[pair, row],
            points=assignment.points[pair, col],
            weights=weight,
            batch_index=assignment.pair_batch[pair],
            entries=torch.stack([pair, row, col], dim=1),
        )


def slice_best_rows(
    assignment: LocalAssignment, threshold: float, reject_dustbin_rows: bool, mutual: bool
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The rows whose best candidate passes the extraction rule of :class:`BestPerRow`.

    Returns:
        pair: (K,) patch pair of each kept row.
        row: (K,) the row within its patch pair.
        weight: (K,) the best candidate's weight (differentiable).
        score: (K,) its score in the slice (``topk_logits``, detached): the fine score, or chance's random
            confidence.
    """
    best_col = assignment.topk_index[..., 0]  # (P, m)
    best_log = assignment.topk_log_weights[..., 0]
    weight = assignment.topk_weights[..., 0]
    real = torch.isfinite(assignment.topk_logits[..., 0]) & assignment.row_mask
    keep = real & (weight > 0) & (weight >= threshold)
    if reject_dustbin_rows:
        keep = keep & (best_log > assignment.log_dustbin)
    if mutual:
        keep = keep & _is_column_best(assignment, best_col)
    pair, row = keep.nonzero(as_tuple=True)
    return pair, row, weight[pair, row], assignment.topk_logits[pair, row, 0].detach()


def _is_column_best(assignment: LocalAssignment, best_col: Tensor) -> Tensor:
    """(P, m) whether each row is its best column's best row.

    The columns are judged on the formulation's plan with the top-k slice written over it, so a refined
    slice changes the check, and an unrefined one gives the plan's own mutual check.
    """
    plan = assignment.plan
    inner = plan.log_assignment[:, : plan.num_rows, : plan.num_cols].detach()
    real = torch.isfinite(assignment.topk_logits)
    current = torch.where(real, assignment.topk_log_weights.detach(), inner.gather(2, assignment.topk_index))
    inner = inner.scatter(2, assignment.topk_index, current)
    best_row = inner.argmax(dim=1)  # (P, n)
    rows = torch.arange(inner.shape[1], device=best_col.device)
    return best_row.gather(1, best_col) == rows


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
