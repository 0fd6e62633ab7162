"""Fine matching formulations: per candidate patch pair, scores -> an assignment with dustbin mass.

Each candidate patch pair p gives a small proper matrix: rows are that image patch's m fine pixels, columns
that point patch's n points, padded (``row_mask``, ``col_mask`` say which are real; m', n' count them).
Every formulation returns a :class:`FineAssignment` whose ``log_assignment`` is ``(P, m + 1, n + 1)``: the
inner block is the log assignment, the last column each row's unmatched (dustbin) mass and the last row
each column's, so later stages read "dustbin mass" the same way for every formulation.

Marginals of the real m' x n' block (after the iterations):

============================  ==============================  ==============================
formulation                   row sums                        column sums
============================  ==============================  ==============================
:class:`StrictDS`             min(m', n') / m'                min(m', n') / n'
:class:`PartialDS`            <= 1, all rows sum to s         <= 1, all columns sum to s
:class:`PartialDSDustbin`     inner + dustbin = 1             inner + dustbin = 1
:class:`MutualTopK`           hard mutual top-k x cosine      (not a transport plan)
============================  ==============================  ==============================

Everything runs in log space on finite values: padded entries hold a large finite negative
(:func:`large_negative`) inside the iterations, so logsumexp never sees an all ``-inf`` row, and are set
to ``-inf`` only in the returned ``log_assignment``.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.models.matching.losses import CircleMargins, fine_circle_loss
from dmm_align.registry import AXES

__all__ = [
    "FineAssignment",
    "FineFormulation",
    "MutualTopK",
    "StrictDS",
    "PartialDS",
    "PartialDSDustbin",
    "RandomAssignment",
    "extract_matches",
    "topk_candidates",
    "log_sinkhorn",
    "log_sinkhorn_implicit",
    "SINKHORN_GRADIENTS",
    "log_partial_sinkhorn",
    "scaling_partial_sinkhorn",
    "partial_sinkhorn",
    "unmatched_log_mass",
    "log1mexp",
    "assignment_nll",
    "large_negative",
]

UNMATCHED_EPS = 1e-6
"""Floor of the unmatched mass 1 - sum, so its log (and the loss on it) stays finite."""


def large_negative(dtype: torch.dtype) -> float:
    """A finite stand-in for ``-inf``: its exp underflows to 0, yet a sum of a few never overflows."""
    return torch.finfo(dtype).min / 16


@dataclass(frozen=True)
class FineAssignment:
    """The output of a fine formulation for P patch pairs of m rows (pixels) x n columns (points).

    Attributes:
        log_assignment: (P, m + 1, n + 1) log assignment with a dustbin row and column appended. Without a
            dustbin, the last column holds log(1 - row sum) (floored at ``UNMATCHED_EPS``), the last row the
            same per column, and the corner is ``-inf``. Padded rows and columns are ``-inf``.
        weights: (P, m, n) soft match weights in [0, 1], 0 on padding.
        row_mask: (P, m) real rows.
        col_mask: (P, n) real columns.
        has_dustbin: whether the dustbin row/column are part of the transport problem (then a row's best
            entry must also beat its dustbin mass to be extracted).
        scores: (P, m, n) the formulation's input scores, for losses defined on them (mutual top-k) and for
            ranking correspondences across patch pairs (chance: its random confidences).
        log_row_demand: (P, m) log of each row's mass before its row constraint clamps it (partial transport;
            ``None`` elsewhere): the row sums to min(1, exp(log_row_demand)).
    """

    log_assignment: Tensor
    weights: Tensor
    row_mask: Tensor
    col_mask: Tensor
    has_dustbin: bool = False
    scores: Tensor | None = None
    log_row_demand: Tensor | None = None

    @property
    def num_rows(self) -> int:
        return int(self.weights.shape[1])

    @property
    def num_cols(self) -> int:
        return int(self.weights.shape[2])

    @property
    def entry_mask(self) -> Tensor:
        """(P, m, n) real entries."""
        return self.row_mask[:, :, None] & self.col_mask[:, None, :]

    @property
    def row_dustbin(self) -> Tensor:
        """(P, m) log dustbin (unmatched) mass of each row, ``-inf`` on padded rows."""
        return self.log_assignment[:, : self.num_rows, self.num_cols]

    @property
    def col_dustbin(self) -> Tensor:
        """(P, n) log dustbin (unmatched) mass of each column, ``-inf`` on padded columns."""
        return self.log_assignment[:, self.num_rows, : self.num_cols]


class FineFormulation(nn.Module, ABC):
    """A fine formulation (the ``formulation`` axis): scores of each patch pair -> :class:`FineAssignment`,
    and its loss.

    Attributes:
        has_dustbin: the dustbin row/column take part in the transport problem.
        cosine_scores: its scores are cosine similarities of the fine features (hard matching) instead of
            scaled dot products.
    """

    has_dustbin: ClassVar[bool] = False
    cosine_scores: ClassVar[bool] = False

    def scores(self, img_feats: Tensor, pcd_feats: Tensor) -> Tensor:
        """(P, m, n) scores of (P, m, C) pixel and (P, n, C) point features."""
        if self.cosine_scores:
            return F.normalize(img_feats, dim=-1) @ F.normalize(pcd_feats, dim=-1).transpose(1, 2)
        return img_feats @ pcd_feats.transpose(1, 2) / img_feats.shape[-1] ** 0.5

    @abstractmethod
    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        """Assign the rows of each patch pair to its columns.

        Args:
            scores: (P, m, n) matching scores (scaled dot products; cosine similarities for mutual top-k).
            row_mask: (P, m) real rows.
            col_mask: (P, n) real columns.
            pair_seeds: (P,) long, a seed per patch pair derived from its image / cloud pair, for the
                formulations that draw random numbers (chance): their draws then depend on the pair alone,
                not on the batch it came in or on the calls before. Deterministic formulations ignore it.
        """

    @abstractmethod
    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        """The training loss of this formulation.

        Args:
            assignment: this formulation's output.
            gt_col: (P, m) long, each row's GT column in [0, n), n = unmatched.
            gt_row: (P, n) long, each column's GT row in [0, m), m = unmatched.

        Returns:
            A scalar.
        """


# ----------------------------------------------------------------------------------------------------------
# log-space building blocks


def log1mexp(x: Tensor) -> Tensor:
    """log(1 - exp(x)) for x < 0, accurate near 0 and for very negative x (Maechler's two branches)."""
    return torch.where(x > -math.log(2.0), torch.log(-torch.expm1(x)), torch.log1p(-torch.exp(x)))


def unmatched_log_mass(log_entries: Tensor, dim: int, eps: float = UNMATCHED_EPS) -> Tensor:
    """log(max(1 - sum exp(log_entries), eps)) along ``dim``.

    Args:
        log_entries: (P, m, n) finite log entries (padding at :func:`large_negative`, never ``-inf``).
        dim: 2 for each row's unmatched mass, 1 for each column's.
        eps: floor of the unmatched mass.

    Returns:
        (P, m) or (P, n) log unmatched mass.
    """
    log_sum = torch.logsumexp(log_entries, dim=dim).clamp(max=math.log1p(-eps))
    return log1mexp(log_sum)


def _kernel_times(kernel: Tensor, columns: Tensor, work: Tensor) -> Tensor:
    """``K x`` per patch pair: (P, R, C) kernel, (P, C) vector -> (P, R), with ``work`` (P, R, C) scratch.

    A broadcast product into ``work`` and a sum over the contiguous dimension: at the fine stage's (64, 64, 64)
    in float64 on 2 CPU cores about 65 us, where a batched matrix-vector product (``torch.bmm`` with one
    column) takes about 150 us, most of it per-matrix overhead. The scratch is reused across the iterations:
    a fresh 2 MiB product each time is memory the allocator hands back to the system and faults in again.
    """
    return torch.mul(kernel, columns[:, None, :], out=work).sum(2)


def _kernel_t_times(kernel: Tensor, rows: Tensor, work: Tensor) -> Tensor:
    """``K^T y`` per patch pair: (P, R, C) kernel, (P, R) vector -> (P, C) (as :func:`_kernel_times`)."""
    return torch.mul(kernel, rows[:, :, None], out=work).sum(1)


def log_sinkhorn(log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor:
    """Balanced log-space Sinkhorn: scale exp(log_kernel) to row marginals mu and column marginals nu.

    The last half-step normalises the columns, so column sums are exact and row sums converge.

    Args:
        log_kernel: (P, R, C) finite log kernel (padding at :func:`large_negative`).
        log_mu: (P, R) log row marginals (padding at :func:`large_negative`).
        log_nu: (P, C) log column marginals; sum mu = sum nu per patch pair.
        iterations: number of (row, column) normalisation pairs.

    Returns:
        (P, R, C) log transport plan.
    """
    log_v = torch.zeros_like(log_nu)
    log_u = torch.zeros_like(log_mu)
    for _ in range(iterations):
        log_u = log_mu - torch.logsumexp(log_kernel + log_v[:, None, :], dim=2)
        log_v = log_nu - torch.logsumexp(log_kernel + log_u[:, :, None], dim=1)
    return log_kernel + log_u[:, :, None] + log_v[:, None, :]


def scaling_sinkhorn(log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor | None:
    """:func:`log_sinkhorn`'s iterations in scaling form (``u = mu / K v``, ``v = nu / K^T u``), in float64.

    The same iterates as the log-space form, two matrix-vector products per iteration (:func:`_kernel_times`)
    instead of two log-sum-exps over the whole block (several times faster on a CPU). Each row of the kernel is divided by
    its largest entry, so a row's sum never underflows; a column whose entries all lie more than about 700
    below their rows' largest ones would, and then None is returned (the caller falls back to the log
    space). The values agree with :func:`log_sinkhorn`'s to float32 rounding, not bit for bit.

    Args and shapes as :func:`log_sinkhorn`.

    Returns:
        (P, R, C) log transport plan in ``log_kernel``'s dtype (padding finite, near
        :func:`large_negative`), or None where the scaling form under- or overflows.
    """
    if iterations < 1:
        return None
    wide = torch.float64
    kernel_log = log_kernel.detach().to(wide)
    log_mu, log_nu = log_mu.detach().to(wide), log_nu.detach().to(wide)  # (P, R), (P, C)
    row_max = kernel_log.amax(dim=2)  # (P, R)
    kernel = torch.exp(kernel_log - row_max[:, :, None])  # (P, R, C), every row's largest entry 1
    mu, nu = log_mu.exp(), log_nu.exp()  # padding: 0
    real_row, real_col = mu > 0, nu > 0
    v = torch.ones_like(nu)
    row_sums = torch.ones_like(mu)
    work = torch.empty_like(kernel)
    for _ in range(iterations):
        row_sums = _kernel_times(kernel, v, work)  # (P, R)
        u = torch.where(real_row, mu / row_sums, 0.0)  # a fully padded pair's rows sum to 0: 0 / 0 -> 0
        v = torch.where(real_col, nu / _kernel_t_times(kernel, u, work), 0.0)  # (P, C)
    real_sums = row_sums[real_row]
    if not (torch.isfinite(v).all() and torch.isfinite(real_sums).all() and bool((real_sums > 0).all())
            and bool((v[real_col] > 0).all())):
        return None
    # log u and log v of the unshifted kernel; padding rows and columns keep their log marginals (finite)
    log_u = torch.where(real_row, log_mu - row_sums.log(), log_mu) - row_max  # (P, R)
    log_v = torch.where(real_col, v.log(), log_nu)  # (P, C)
    return (kernel_log + log_u[:, :, None] + log_v[:, None, :]).to(log_kernel.dtype)


def sinkhorn_without_graph(log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor:
    """The balanced Sinkhorn's plan without an autograd graph: :func:`scaling_sinkhorn`, or
    :func:`log_sinkhorn` where the scaling form under- or overflows."""
    with torch.no_grad():
        log_plan = scaling_sinkhorn(log_kernel, log_mu, log_nu, iterations)
        return log_plan if log_plan is not None else log_sinkhorn(log_kernel, log_mu, log_nu, iterations)


class _ImplicitLogSinkhorn(torch.autograd.Function):
    """:func:`log_sinkhorn`'s iterations without a graph; the gradient through the converged plan's optimality
    conditions instead of through the unrolled iterations (see :func:`log_sinkhorn_implicit`)."""

    @staticmethod
    def forward(ctx, log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor:
        log_plan = sinkhorn_without_graph(log_kernel, log_mu, log_nu, iterations)
        ctx.save_for_backward(log_plan, log_mu, log_nu)
        return log_plan

    @staticmethod
    def backward(ctx, grad_plan: Tensor) -> tuple[Tensor, None, None, None]:
        log_plan, log_mu, log_nu = ctx.saved_tensors
        return _implicit_kernel_gradient(log_plan, log_mu, log_nu, grad_plan), None, None, None


def _implicit_kernel_gradient(log_plan: Tensor, log_mu: Tensor, log_nu: Tensor, grad_plan: Tensor) -> Tensor:
    """dL/d log_kernel of ``log_plan = log_kernel + u 1^T + 1 v^T`` with (u, v) fixed by the plan's marginals.

    Differentiating the marginal conditions gives ``H [du; dv] = -[rowsum(P dC); colsum(P dC)]`` with
    ``H = [[diag(r), P], [P^T, diag(c)]]`` (r, c: the plan's row and column sums), so with ``H [a; b] =
    [G 1; G^T 1]`` (G = dL/d log_plan) the gradient is ``G - P * (a 1^T + 1 b^T)``. H is singular along
    (1, -1) over the real rows and columns, which G's row and column sums are orthogonal to (both sum to
    sum G); adding that direction's projector makes H invertible without changing the solution. Padding
    rows and columns (marginal at :func:`large_negative`) get a unit diagonal and a zero right-hand side.

    Args:
        log_plan: (P, R, C) log plan.
        log_mu, log_nu: (P, R), (P, C) log marginals (padding at :func:`large_negative`).
        grad_plan: (P, R, C) gradient of the loss in the log plan.

    Returns:
        (P, R, C) gradient in the log kernel.
    """
    dtype = torch.promote_types(log_plan.dtype, torch.float64)
    plan = log_plan.to(dtype).exp()
    grad = grad_plan.to(dtype)
    neg = large_negative(log_mu.dtype) / 2
    real = torch.cat([log_mu > neg, log_nu > neg], dim=1).to(dtype)  # (P, R + C)
    num_rows = log_mu.shape[1]
    diagonal = torch.cat([plan.sum(2), plan.sum(1)], dim=1) * real + (1.0 - real)  # (P, R + C)
    system = torch.diag_embed(diagonal)
    system[:, :num_rows, num_rows:] = plan * real[:, :num_rows, None] * real[:, None, num_rows:]
    system[:, num_rows:, :num_rows] = system[:, :num_rows, num_rows:].transpose(1, 2)
    null = torch.cat([real[:, :num_rows], -real[:, num_rows:]], dim=1)  # (P, R + C)
    null = null / null.norm(dim=1, keepdim=True).clamp_min(1.0)
    scale = diagonal.mean(1, keepdim=True)[:, :, None]  # the projector at H's scale keeps it conditioned
    system = system + scale * null[:, :, None] * null[:, None, :]
    rhs = torch.cat([grad.sum(2), grad.sum(1)], dim=1) * real  # (P, R + C)
    dual = torch.linalg.solve(system, rhs[..., None])[..., 0]
    grad_kernel = grad - plan * (dual[:, :num_rows, None] + dual[:, None, num_rows:])
    return grad_kernel.to(grad_plan.dtype)


def log_sinkhorn_implicit(log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor, iterations: int) -> Tensor:
    """:func:`log_sinkhorn` with its gradient from the optimality conditions of the converged plan.

    The forward pass runs :func:`log_sinkhorn`'s iterations in scaling form (:func:`sinkhorn_without_graph`:
    its values to float32 rounding, several times faster); it keeps no graph of its iterations, and the
    backward pass is one batched (R + C) x (R + C) linear solve per patch pair (implicit differentiation,
    as in Eisenberger et al. 2022 and theseus) instead of the unrolled iterations' reverse pass. The two
    gradients agree as far as the iterations have converged. The marginals are treated as constants.

    Args:
        log_kernel: (P, R, C) finite log kernel (padding at :func:`large_negative`).
        log_mu: (P, R) log row marginals, no gradient.
        log_nu: (P, C) log column marginals, no gradient.
        iterations: number of (row, column) normalisation pairs.

    Returns:
        (P, R, C) log transport plan.
    """
    if log_mu.requires_grad or log_nu.requires_grad:
        raise ValueError("log_sinkhorn_implicit treats the marginals as constants: detach them or use log_sinkhorn")
    if not (torch.is_grad_enabled() and log_kernel.requires_grad):
        return sinkhorn_without_graph(log_kernel, log_mu, log_nu, iterations)
    return _ImplicitLogSinkhorn.apply(log_kernel, log_mu, log_nu, iterations)


SINKHORN_GRADIENTS = {"unrolled": log_sinkhorn, "implicit": log_sinkhorn_implicit}
"""How a balanced Sinkhorn formulation backpropagates: through its unrolled iterations, or implicitly."""


def log_partial_sinkhorn(log_kernel: Tensor, log_mass: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """Entropic partial transport: the KL projection of exp(log_kernel) onto {row sums <= 1, column sums
    <= 1, total mass = s} (Benamou et al. 2015, Sec. 5.2), by block coordinate ascent on its dual.

    The plan is ``kernel * u v^T * w`` with ``u, v <= 1`` and a scalar ``w`` per pair:
    ``log_u = min(0, -log(w K v))``, ``log_v = min(0, -log(w K^T u))``, ``log_w = log s - log(u^T K v)``.
    The total mass makes the entries of a pair compete from the start, as in a softmax over the pair, until a
    row or column reaches 1; without it a row below 1 is the kernel itself and only saturated rows compete.
    The last step projects the columns, so column sums are <= 1 exactly and the row sums and the total
    converge to <= 1 and s.

    Args:
        log_kernel: (P, R, C) finite log kernel (padding at :func:`large_negative`).
        log_mass: (P,) log total mass s, feasible when s < min(real rows, real columns).
        iterations: number of (mass, row, column) steps.

    Returns:
        (P, R, C) log partial transport plan and (P, R) log row demand ``log(w K v)``, each row's mass before
        its constraint: the row sums to min(1, demand).
    """
    log_v = log_kernel.new_zeros(log_kernel.shape[0], log_kernel.shape[2])
    log_u = log_kernel.new_zeros(log_kernel.shape[0], log_kernel.shape[1])
    for _ in range(iterations):
        log_scaled = log_kernel + log_u[:, :, None] + log_v[:, None, :]
        log_w = log_mass - torch.logsumexp(log_scaled.flatten(1), dim=1)
        log_u = (-log_w[:, None] - torch.logsumexp(log_kernel + log_v[:, None, :], dim=2)).clamp(max=0.0)
        log_v = (-log_w[:, None] - torch.logsumexp(log_kernel + log_u[:, :, None], dim=1)).clamp(max=0.0)
    log_plan = log_kernel + log_u[:, :, None] + log_v[:, None, :] + log_w[:, None, None]
    return log_plan, log_w[:, None] + torch.logsumexp(log_kernel + log_v[:, None, :], dim=2)


def _safe_log(x: Tensor) -> Tensor:
    """log(x) with x = 0 mapped to :func:`large_negative` instead of ``-inf``."""
    return torch.where(x > 0, torch.log(x.clamp_min(torch.finfo(x.dtype).tiny)), large_negative(x.dtype))


def _real_counts(row_mask: Tensor, col_mask: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(P,) numbers of real rows m' and real columns n'."""
    return row_mask.sum(1).to(dtype), col_mask.sum(1).to(dtype)


def _masked_kernel(scores: Tensor, row_mask: Tensor, col_mask: Tensor, temperature: float) -> Tensor:
    """(P, m, n) scores / temperature on real entries, padding at :func:`large_negative`."""
    entry = row_mask[:, :, None] & col_mask[:, None, :]
    return torch.where(entry, scores / temperature, large_negative(scores.dtype))


def _with_dustbin(inner: Tensor, dust_col: Tensor, dust_row: Tensor, corner: Tensor) -> Tensor:
    """(P, m + 1, n + 1) from the (P, m, n) block, (P, m) last column, (P, n) last row and (P,) corner."""
    bottom = torch.cat([dust_row, corner[:, None]], dim=1)[:, None]
    return torch.cat([torch.cat([inner, dust_col[:, :, None]], dim=2), bottom], dim=1)


def _assemble(
    inner: Tensor,
    row_dust: Tensor,
    col_dust: Tensor,
    corner: Tensor,
    row_mask: Tensor,
    col_mask: Tensor,
    has_dustbin: bool,
    scores: Tensor,
    weights: Tensor | None = None,
) -> FineAssignment:
    """Stack the inner block, dustbin column/row and corner into a :class:`FineAssignment`.

    Args:
        inner: (P, m, n) log assignment (values on padded entries are ignored).
        row_dust: (P, m) log dustbin mass per row.
        col_dust: (P, n) log dustbin mass per column.
        corner: (P,) log dustbin-to-dustbin entry (ignored without a dustbin).
        weights: (P, m, n) explicit weights; default exp(inner) on real entries.
    """
    num_pairs, num_rows, num_cols = inner.shape
    full = _with_dustbin(inner, row_dust, col_dust, corner)
    ones = row_mask.new_ones(num_pairs, 1)
    row_ext = torch.cat([row_mask, ones], dim=1)
    col_ext = torch.cat([col_mask, ones], dim=1)
    valid = row_ext[:, :, None] & col_ext[:, None, :]
    corner_valid = (row_mask.any(1) | col_mask.any(1)) & has_dustbin
    valid[:, num_rows, num_cols] = corner_valid
    entry = valid[:, :num_rows, :num_cols]
    if weights is None:
        weights = torch.where(entry, inner, large_negative(inner.dtype)).exp()
    return FineAssignment(
        log_assignment=full.masked_fill(~valid, float("-inf")),
        weights=weights,
        row_mask=row_mask,
        col_mask=col_mask,
        has_dustbin=has_dustbin,
        scores=scores,
    )


def _assemble_without_dustbin(
    log_plan: Tensor, row_mask: Tensor, col_mask: Tensor, scores: Tensor
) -> FineAssignment:
    """A transport plan without dustbin: append each row's/column's unmatched mass as the dustbin."""
    entry = row_mask[:, :, None] & col_mask[:, None, :]
    log_plan = torch.where(entry, log_plan, large_negative(log_plan.dtype))
    corner = log_plan.new_full(log_plan.shape[:1], float("-inf"))
    return _assemble(
        log_plan, unmatched_log_mass(log_plan, 2), unmatched_log_mass(log_plan, 1), corner,
        row_mask, col_mask, False, scores,
    )


def _assemble_hard(
    selected: Tensor, weights: Tensor, row_mask: Tensor, col_mask: Tensor, scores: Tensor
) -> FineAssignment:
    """A hard assignment: ``selected`` entries with their ``weights``; unmatched mass in linear space."""
    tiny = torch.finfo(weights.dtype).tiny
    inner = torch.where(selected, torch.log(weights.clamp_min(tiny)), float("-inf"))
    row_dust = torch.log((1 - weights.sum(2)).clamp_min(UNMATCHED_EPS))
    col_dust = torch.log((1 - weights.sum(1)).clamp_min(UNMATCHED_EPS))
    corner = weights.new_full(weights.shape[:1], float("-inf"))
    return _assemble(inner, row_dust, col_dust, corner, row_mask, col_mask, False, scores, weights=weights)


# ----------------------------------------------------------------------------------------------------------
# losses


def _check_ground_truth(gt_col: Tensor, gt_row: Tensor, row_mask: Tensor, col_mask: Tensor) -> None:
    """Raise if a real row/column's GT is out of [0, n] / [0, m] or matched to a padded entry."""
    num_rows, num_cols = row_mask.shape[1], col_mask.shape[1]
    col_ext = torch.cat([col_mask, col_mask.new_ones(col_mask.shape[0], 1)], dim=1)
    row_ext = torch.cat([row_mask, row_mask.new_ones(row_mask.shape[0], 1)], dim=1)
    bad_row = (gt_col < 0) | (gt_col > num_cols) | ~col_ext.gather(1, gt_col.clamp(0, num_cols))
    bad_col = (gt_row < 0) | (gt_row > num_rows) | ~row_ext.gather(1, gt_row.clamp(0, num_rows))
    if bool((bad_row & row_mask).any()) or bool((bad_col & col_mask).any()):
        raise ValueError(
            "fine GT must give each real row a real column or n (unmatched) and each real column a real row "
            f"or m (unmatched); got values outside that for m={num_rows}, n={num_cols}"
        )


def assignment_nll(
    assignment: FineAssignment,
    gt_col: Tensor,
    gt_row: Tensor,
    unmatched_rows: bool,
    unmatched_cols: bool,
) -> Tensor:
    """Negative log-likelihood of the GT entries of ``log_assignment``, matched and unmatched balanced.

    Terms: every GT match (i, gt_col[i]) once; with ``unmatched_rows`` each GT-unmatched real row's last
    column (dustbin / unmatched mass); with ``unmatched_cols`` each GT-unmatched real column's last row.
    The loss is the mean over the match terms plus the mean over the unmatched terms (each 0 when there is
    none): fine pixels far outnumber points, so most rows are unmatched, and a plain mean over all terms is
    minimized by sending every row to the dustbin.

    Args:
        assignment: a formulation's output, (P, m + 1, n + 1) log assignment.
        gt_col: (P, m) long GT column per row, n = unmatched.
        gt_row: (P, n) long GT row per column, m = unmatched.

    Returns:
        A scalar.
    """
    la = assignment.log_assignment
    num_rows, num_cols = assignment.num_rows, assignment.num_cols
    _check_ground_truth(gt_col, gt_row, assignment.row_mask, assignment.col_mask)
    row_terms = la[:, :num_rows, :].gather(2, gt_col[:, :, None]).squeeze(2)  # (P, m)
    matched = assignment.row_mask & (gt_col < num_cols)
    unmatched_row = assignment.row_mask & (gt_col == num_cols) & unmatched_rows
    col_terms = la[:, :, :num_cols].gather(1, gt_row[:, None, :]).squeeze(1)  # (P, n)
    unmatched_col = assignment.col_mask & (gt_row == num_rows) & unmatched_cols
    match_loss = -torch.where(matched, row_terms, 0.0).sum() / matched.sum().clamp_min(1)
    unmatched_total = torch.where(unmatched_row, row_terms, 0.0).sum() + torch.where(unmatched_col, col_terms, 0.0).sum()
    unmatched_loss = -unmatched_total / (unmatched_row.sum() + unmatched_col.sum()).clamp_min(1)
    return match_loss + unmatched_loss


# ----------------------------------------------------------------------------------------------------------
# formulations


@AXES["formulation"].register("mutual_topk")
class MutualTopK(FineFormulation):
    """2D3D-MATR-style hard matching: mutual top-k on cosine similarity above a threshold.

    Entry (i, j) is kept when j is among row i's top-k real columns, i among column j's top-k real rows and
    cos(i, j) >= threshold (2D3D-MATR uses k = 2, threshold 0.75, strict >). Weights are that indicator
    times the cosine (clamped to [0, 1]); the unmatched mass is 1 - the row (column) sum of weights.

    Loss: 2D3D-MATR's fine circle loss (:func:`fine_circle_loss`, defaults of its config: margins 0.1 / 1.4,
    optima 0.1 / 1.4, log scale 24) on d = 2 - 2 cos. Positives are the GT matches; negatives every other
    real entry of the anchor's row or column. 2D3D-MATR draws its negatives by distance (> 0.1 m or > 12 px)
    over sampled GT correspondences; the per-patch GT here has indices, not distances, so there is no
    ignore band between positives and negatives.

    Args:
        k: mutual top-k.
        threshold: minimal cosine similarity.
        margins: the circle loss's margins, optima and log scale.
    """

    cosine_scores: ClassVar[bool] = True

    def __init__(self, k: int = 1, threshold: float = 0.75, margins: CircleMargins = CircleMargins()) -> None:
        super().__init__()
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = k
        self.threshold = threshold
        self.margins = margins

    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        entry = row_mask[:, :, None] & col_mask[:, None, :]
        masked = torch.where(entry, scores, float("-inf")).detach()
        row_top = torch.zeros_like(entry)
        col_top = torch.zeros_like(entry)
        if scores.shape[2] > 0:
            row_top.scatter_(2, masked.topk(min(self.k, scores.shape[2]), dim=2).indices, True)
        if scores.shape[1] > 0:
            col_top.scatter_(1, masked.topk(min(self.k, scores.shape[1]), dim=1).indices, True)
        selected = row_top & col_top & entry & (scores >= self.threshold)
        weights = torch.where(selected, scores.clamp(0.0, 1.0), 0.0)
        return _assemble_hard(selected, weights, row_mask, col_mask, scores)

    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        if assignment.scores is None:
            raise ValueError("MutualTopK.loss needs the cosine similarities in assignment.scores")
        _check_ground_truth(gt_col, gt_row, assignment.row_mask, assignment.col_mask)
        entry = assignment.entry_mask
        num_rows, num_cols = assignment.num_rows, assignment.num_cols
        if entry.numel() == 0:
            return assignment.scores.new_zeros(())
        from_rows = torch.zeros_like(entry).scatter(
            2, gt_col.clamp(max=num_cols - 1)[:, :, None], (gt_col < num_cols)[:, :, None]
        )
        from_cols = torch.zeros_like(entry).scatter(
            1, gt_row.clamp(max=num_rows - 1)[:, None, :], (gt_row < num_rows)[:, None, :]
        )
        positive = (from_rows | from_cols) & entry
        return fine_circle_loss(assignment.scores, positive, entry & ~positive, self.margins)



@dataclass(frozen=True)
class _PartialTape:
    """What the reverse pass of :func:`scaling_partial_sinkhorn` reads of its forward iterations, in float64.

    ``kernel`` (P, R, C) is the row-shifted kernel, ``real_row`` / ``real_col`` (P, R) / (P, C) its real rows
    and columns. The per-iteration vectors are stacked along dim 0 (T = iterations): ``exp_v`` (T + 1, P, C)
    the column scalings each row product ``K v`` read and ``row_sums`` (T + 1, P, R) those products (the last
    one the row demand's); ``mass_weights`` (T, P, R) the softmax of the total mass's log-sum-exp; ``pre_u``
    (T, P, R) and ``pre_v`` (T, P, C) the row and column scalings before their clamps; ``exp_rows`` (T, P, R)
    the shifted row factors each column product ``K^T u`` read and ``col_sums`` (T, P, C) those products.
    """

    kernel: Tensor
    real_row: Tensor
    real_col: Tensor
    exp_v: Tensor
    row_sums: Tensor
    mass_weights: Tensor
    pre_u: Tensor
    exp_rows: Tensor
    col_sums: Tensor
    pre_v: Tensor


_TAPE_VECTORS = tuple(field.name for field in dataclasses.fields(_PartialTape))[3:]


def _partial_scaling_forward(
    log_kernel: Tensor, log_mass: Tensor, iterations: int, record: bool
) -> tuple[Tensor, Tensor, bool, _PartialTape | None]:
    """:func:`scaling_partial_sinkhorn`'s iterations, without an autograd graph.

    Args:
        log_kernel: (P, R, C) finite log kernel (padding at :func:`large_negative`), no gradient taken here.
        log_mass: (P,) log total mass.
        iterations: number of (mass, row, column) steps, >= 1.
        record: keep the tape of the iterations for :func:`_partial_scaling_backward`.

    Returns:
        (P, R, C) log plan and (P, R) log row demand in float64, whether a real row or column sum underflowed,
        and the tape (None without ``record``).
    """
    wide = torch.float64
    neg = large_negative(log_kernel.dtype) / 2
    real_row = (log_kernel > neg).any(dim=2)  # (P, R)
    real_col = (log_kernel > neg).any(dim=1)  # (P, C)
    kernel_log = log_kernel.to(wide)
    row_max = kernel_log.amax(dim=2)  # (P, R), a constant shift: the plan does not depend on it
    kernel = torch.exp(kernel_log - row_max[:, :, None])  # (P, R, C), every row's largest entry 1
    log_mass = log_mass.to(wide)
    log_u = kernel_log.new_zeros(kernel_log.shape[:2])  # (P, R)
    log_v = kernel_log.new_zeros(kernel_log.shape[0], kernel_log.shape[2])  # (P, C)
    tape: dict[str, list[Tensor]] = {name: [] for name in _TAPE_VECTORS}
    work = torch.empty_like(kernel)

    def log_k_v(log_v: Tensor) -> Tensor:
        """log (K v) per row: row_max + log (K' v); padding rows, whose sums are never read, at 1."""
        exp_v = log_v.exp()
        sums = _kernel_times(kernel, exp_v, work)  # (P, R)
        tape["row_sums"].append(sums)  # kept with or without ``record``: the underflow test reads them
        if record:
            tape["exp_v"].append(exp_v)
        return row_max + torch.where(real_row, sums, 1.0).log()

    for _ in range(iterations):
        log_kv = log_k_v(log_v)
        mass_terms = log_u + log_kv  # (P, R); padding rows' terms underflow
        log_total = torch.logsumexp(mass_terms, dim=1)  # (P,)
        minus_log_w = (log_total - log_mass)[:, None]  # (P, 1), log_w = log s - log (u^T K v)
        pre_u = minus_log_w - log_kv
        log_u = pre_u.clamp(max=0.0)
        # log (K^T u)_c = shift + log sum_r K'_rc exp(row_max_r + log u_r - shift), shifted per pair
        row_log = torch.where(real_row, row_max + log_u, neg)  # (P, R)
        shift = row_log.amax(dim=1, keepdim=True)  # (P, 1), a constant shift
        exp_rows = (row_log - shift).exp()
        col_sums = _kernel_t_times(kernel, exp_rows, work)  # (P, C)
        pre_v = (minus_log_w - shift) - torch.where(real_col, col_sums, 1.0).log()
        log_v = torch.where(real_col, pre_v.clamp(max=0.0), 0.0)  # as in log space, where a padding column's sum is ~0
        tape["col_sums"].append(col_sums)
        if record:
            tape["mass_weights"].append(torch.exp(mass_terms - log_total[:, None]))
            tape["pre_u"].append(pre_u)
            tape["exp_rows"].append(exp_rows)
            tape["pre_v"].append(pre_v)
    log_kv = log_k_v(log_v)
    stacked = {name: torch.stack(vectors) for name, vectors in tape.items() if vectors}  # (T [+ 1], P, R or C)
    underflow = (real_row & (stacked["row_sums"] <= 0)).any() | (real_col & (stacked["col_sums"] <= 0)).any()
    log_w = -minus_log_w[:, 0]
    log_plan = kernel_log + log_u[:, :, None] + log_v[:, None, :] + log_w[:, None, None]
    log_demand = log_w[:, None] + log_kv
    tape_out = _PartialTape(kernel, real_row, real_col, **stacked) if record else None
    return log_plan, log_demand, bool(underflow), tape_out


def _partial_scaling_backward(tape: _PartialTape, grad_plan: Tensor, grad_demand: Tensor) -> tuple[Tensor, Tensor]:
    """The reverse pass of :func:`_partial_scaling_forward`'s iterations, written out.

    The same chain rule autograd would apply to the recorded iterations (clamps pass their gradient where the
    value is <= 0, as ``torch.clamp``'s does), with one difference in how it is summed: each matrix-vector
    product adds an outer product to the kernel's gradient, and instead of 2T + 1 (P, R, C) outer products
    the factors are stacked and summed by one (P, R, 2T + 1) x (P, 2T + 1, C) product.

    Args:
        tape: the forward iterations.
        grad_plan: (P, R, C) gradient in the log plan.
        grad_demand: (P, R) gradient in the log row demand.

    Returns:
        float64 gradients in the log kernel (P, R, C) and in the log total mass (P,).
    """
    kernel, real_row, real_col = tape.kernel, tape.real_row, tape.real_col
    work = torch.empty_like(kernel)
    grad_plan, grad_demand = grad_plan.to(kernel.dtype), grad_demand.to(kernel.dtype)
    row_factors: list[Tensor] = []  # the kernel's gradient is sum_i row_factors[i] (x) col_factors[i]
    col_factors: list[Tensor] = []

    def through_row_product(grad_log_kv: Tensor, step: int) -> Tensor:
        """Back through ``log_kv = row_max + log (K' exp(log_v))``: the gradient in that log_v."""
        grad_sums = torch.where(real_row, grad_log_kv / tape.row_sums[step], 0.0)  # (P, R)
        row_factors.append(grad_sums)
        col_factors.append(tape.exp_v[step])
        return _kernel_t_times(kernel, grad_sums, work) * tape.exp_v[step]

    grad_u = grad_plan.sum(2)  # (P, R)
    grad_w = grad_plan.sum((1, 2)) + grad_demand.sum(1)  # (P,)
    grad_v = grad_plan.sum(1) + through_row_product(grad_demand, tape.exp_v.shape[0] - 1)  # (P, C)
    grad_mass = torch.zeros_like(grad_w)
    for step in reversed(range(tape.pre_u.shape[0])):
        grad_pre_v = torch.where(real_col & (tape.pre_v[step] <= 0), grad_v, 0.0)
        grad_w = grad_w - grad_pre_v.sum(1)
        grad_col_sums = torch.where(real_col, -grad_pre_v / tape.col_sums[step], 0.0)  # (P, C)
        row_factors.append(tape.exp_rows[step])
        col_factors.append(grad_col_sums)
        grad_rows = _kernel_times(kernel, grad_col_sums, work) * tape.exp_rows[step]
        grad_u = grad_u + torch.where(real_row, grad_rows, 0.0)
        grad_pre_u = torch.where(tape.pre_u[step] <= 0, grad_u, 0.0)
        grad_w = grad_w - grad_pre_u.sum(1)
        grad_mass = grad_mass + grad_w
        grad_terms = -grad_w[:, None] * tape.mass_weights[step]  # through the total mass's log-sum-exp
        grad_u = grad_terms  # the previous step's log_u
        grad_v = through_row_product(grad_terms - grad_pre_u, step)  # the previous step's log_v
        grad_w = torch.zeros_like(grad_w)  # each step's log_w is read in its own step only
    # sum_i a_i b_i^T as one product: (P, R, N) x (P, N, C)
    grad_kernel = torch.bmm(torch.stack(row_factors).permute(1, 2, 0), torch.stack(col_factors).transpose(0, 1))
    return grad_plan + grad_kernel * kernel, grad_mass


class _ScalingPartialSinkhorn(torch.autograd.Function):
    """:func:`_partial_scaling_forward` with :func:`_partial_scaling_backward` as its gradient. The third
    output says whether a sum underflowed (the caller then discards the result)."""

    @staticmethod
    def forward(ctx, log_kernel: Tensor, log_mass: Tensor, iterations: int) -> tuple[Tensor, Tensor, Tensor]:
        log_plan, log_demand, underflow, tape = _partial_scaling_forward(log_kernel, log_mass, iterations, record=True)
        ctx.tape = tape
        ctx.mass_dtype = log_mass.dtype
        flag = torch.tensor(underflow)
        ctx.mark_non_differentiable(flag)
        return log_plan.to(log_kernel.dtype), log_demand.to(log_kernel.dtype), flag

    @staticmethod
    def backward(ctx, grad_plan: Tensor, grad_demand: Tensor, _: Tensor) -> tuple[Tensor, Tensor, None]:
        grad_kernel_log, grad_mass = _partial_scaling_backward(ctx.tape, grad_plan, grad_demand)
        return grad_kernel_log.to(grad_plan.dtype), grad_mass.to(ctx.mass_dtype), None


def scaling_partial_sinkhorn(log_kernel: Tensor, log_mass: Tensor, iterations: int) -> tuple[Tensor, Tensor] | None:
    """:func:`log_partial_sinkhorn`'s iterations with the kernel's products in scaling form, in float64.

    The same iterates: ``K v`` and ``K^T u`` are matrix-vector products (:func:`_kernel_times`) with the
    kernel's rows each divided by their largest entry, instead of log-sum-exps over the whole (P, R, C) block at every step;
    only the (P, R) and (P, C) vectors stay in log space (the total mass is a log-sum-exp over the rows). The
    gradient is the unrolled iterations' reverse pass, written out (:func:`_partial_scaling_backward`): the
    iterations keep no autograd graph, and the kernel's gradient is one matrix product instead of an outer
    product per matrix-vector product. A real row or column whose sum underflows (its entries all about 700
    below their rows' largest ones) returns None, and the caller takes the log space. Values agree with
    :func:`log_partial_sinkhorn`'s to float32 rounding, not bit for bit.

    Args and returns as :func:`log_partial_sinkhorn`, or None where the scaling form underflows.
    """
    if iterations < 1:
        return None
    if torch.is_grad_enabled() and (log_kernel.requires_grad or log_mass.requires_grad):
        log_plan, log_demand, underflow = _ScalingPartialSinkhorn.apply(log_kernel, log_mass, iterations)
        return None if bool(underflow) else (log_plan, log_demand)
    log_plan, log_demand, underflowed, _ = _partial_scaling_forward(log_kernel, log_mass, iterations, record=False)
    return None if underflowed else (log_plan.to(log_kernel.dtype), log_demand.to(log_kernel.dtype))


def partial_sinkhorn(log_kernel: Tensor, log_mass: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """The partial transport plan and row demand of :func:`log_partial_sinkhorn`: by
    :func:`scaling_partial_sinkhorn`, or in log space where the scaling form underflows."""
    result = scaling_partial_sinkhorn(log_kernel, log_mass, iterations)
    return result if result is not None else log_partial_sinkhorn(log_kernel, log_mass, iterations)

class _SinkhornFormulation(FineFormulation):
    """Shared arguments of the Sinkhorn formulations.

    Args:
        iterations: number of (row, column) normalisation pairs.
        temperature: fixed divisor of the scores. Not learned: the scores are already scaled dot products of
            unnormalised features, whose norms the network can learn, so a learned temperature is redundant.
        gradient: how the balanced Sinkhorn backpropagates (:data:`SINKHORN_GRADIENTS`): ``unrolled``
            through every iteration, or ``implicit`` through the converged plan (the same forward values).
    """

    gradients: ClassVar[tuple[str, ...]] = tuple(SINKHORN_GRADIENTS)

    def __init__(self, iterations: int = 100, temperature: float = 1.0, gradient: str = "implicit") -> None:
        super().__init__()
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if gradient not in self.gradients:
            raise ValueError(f"{type(self).__name__}: gradient must be one of {self.gradients}, got {gradient!r}")
        self.iterations = iterations
        self.temperature = temperature
        self.gradient = gradient

    def _sinkhorn(self, log_kernel: Tensor, log_mu: Tensor, log_nu: Tensor) -> Tensor:
        """The balanced Sinkhorn of this formulation's gradient setting."""
        return SINKHORN_GRADIENTS[self.gradient](log_kernel, log_mu, log_nu, self.iterations)

    def extra_repr(self) -> str:
        return f"iterations={self.iterations}, temperature={self.temperature:g}, gradient={self.gradient}"


@AXES["formulation"].register("strict_ds")
class StrictDS(_SinkhornFormulation):
    """Strict doubly stochastic: balanced log-space Sinkhorn on the real m' x n' block, no dustbin.

    Marginals: every entry of the smaller side sums to 1, every entry of the larger side to
    min(m', n') / max(m', n') (rows min/m', columns min/n'); for m' = n' the block is doubly stochastic.
    This is the uniform-marginal transport plan scaled by min(m', n'): the same plan as the standard
    rectangular normalisation (marginals 1/m', 1/n'), in units where each element of the smaller side is one
    unit of mass, so entries read as match probabilities in [0, 1].

    Loss: mean NLL of the GT matched entries (rows with a GT column < n). On a rectangular block an entry
    of a larger-side element is at most min/max, so the loss is bounded below by -log(min/max), not 0.
    """

    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        log_kernel = _masked_kernel(scores, row_mask, col_mask, self.temperature)
        num_rows, num_cols = _real_counts(row_mask, col_mask, scores.dtype)
        mass = torch.minimum(num_rows, num_cols)
        neg = large_negative(scores.dtype)
        log_mu = torch.where(row_mask, _safe_log(mass / num_rows.clamp_min(1))[:, None], neg)
        log_nu = torch.where(col_mask, _safe_log(mass / num_cols.clamp_min(1))[:, None], neg)
        log_plan = self._sinkhorn(log_kernel, log_mu, log_nu)
        return _assemble_without_dustbin(log_plan, row_mask, col_mask, scores)

    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        return assignment_nll(assignment, gt_col, gt_row, unmatched_rows=False, unmatched_cols=False)


@AXES["formulation"].register("partial_ds")
class PartialDS(_SinkhornFormulation):
    """Partial doubly stochastic: row and column sums <= 1, a learned total mass, no dustbin
    (:func:`log_partial_sinkhorn`, computed by :func:`partial_sinkhorn`).

    Each pair transports the mass ``s = sigmoid(mass_logit) * min(m', n')``, a learned fraction of the
    largest matching the pair can hold, as in partial optimal transport. Without a total mass the projection
    onto {sums <= 1} leaves every row below 1 as it is: the NLL of its GT entry then raises that entry alone
    and pushes no other entry of the row down, so points compete only in saturated rows and the fine stage
    learns to rank slowly. With it the absolute score level cancels and the pair's entries compete as in a
    softmax until rows saturate.

    Loss: mean NLL over the GT matched entries plus, over the GT-unmatched real rows, the mean of
    log(1 + q), q = the row's demand (its mass before the row constraint): the NLL of "unmatched" with match
    odds q. Its gradient in log q is q / (1 + q) < 1, also in a saturated row, whose sum the constraint holds
    at 1 whatever its scores. The NLL of the unmatched mass, -log(1 - row sum), is flat there and pulls with
    1 / (1 - row sum) just below. With that term, 4 of 8 training batches of a redkitchen checkpoint (seed 1,
    step 2400) held GT-unmatched rows within 1e-4 of 1, and that run's losses had jumped back to their
    initial values around step 2200 (``README.md``).

    Args:
        iterations: number of (mass, row, column) steps.
        temperature: fixed divisor of the scores.
        init_mass: initial mass fraction ``s / min(m', n')`` in (0, 1).
        gradient: ``unrolled`` only.
    """

    # the mass and the clamps of the partial projection have no implicit gradient here
    gradients: ClassVar[tuple[str, ...]] = ("unrolled",)

    def __init__(
        self, iterations: int = 100, temperature: float = 1.0, init_mass: float = 0.5, gradient: str = "unrolled"
    ) -> None:
        super().__init__(iterations, temperature, gradient)
        if not 0 < init_mass < 1:
            raise ValueError(f"init_mass must be in (0, 1), got {init_mass}")
        self.mass_logit = nn.Parameter(torch.tensor(math.log(init_mass / (1 - init_mass))))

    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        num_rows, num_cols = _real_counts(row_mask, col_mask, scores.dtype)
        log_capacity = _safe_log(torch.minimum(num_rows, num_cols))  # (P,)
        log_mass = F.logsigmoid(self.mass_logit.to(scores.dtype)) + log_capacity
        log_kernel = _masked_kernel(scores, row_mask, col_mask, self.temperature)
        log_plan, log_row_demand = partial_sinkhorn(log_kernel, log_mass, self.iterations)
        assignment = _assemble_without_dustbin(log_plan, row_mask, col_mask, scores)
        return dataclasses.replace(assignment, log_row_demand=log_row_demand)

    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        if assignment.log_row_demand is None:
            raise ValueError("PartialDS.loss needs the assignment's log_row_demand (from PartialDS.forward)")
        match_loss = assignment_nll(assignment, gt_col, gt_row, unmatched_rows=False, unmatched_cols=False)
        unmatched = assignment.row_mask & (gt_col == assignment.num_cols)
        unmatched_terms = torch.where(unmatched, F.softplus(assignment.log_row_demand), 0.0)
        return match_loss + unmatched_terms.sum() / unmatched.sum().clamp_min(1)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, mass={torch.sigmoid(self.mass_logit.detach()).item():.3g}"


@AXES["formulation"].register("partial_ds_dustbin")
class PartialDSDustbin(_SinkhornFormulation):
    """SuperGlue-style optimal transport with a learnable dustbin score alpha for the extra row and column.

    Log-space Sinkhorn on the (m' + 1) x (n' + 1) matrix [[S, alpha], [alpha, alpha]] with marginals
    1 per real row, n' for the dustbin row, 1 per real column, m' for the dustbin column, all divided by
    m' + n' inside the iterations and multiplied back afterwards, so each real row (inner + dustbin) and each
    real column sums to 1.

    Loss: SuperGlue's NLL, the mean over GT matches, GT-unmatched rows (their dustbin column entry) and
    GT-unmatched columns (their dustbin row entry).

    Args:
        iterations: number of Sinkhorn iterations.
        init_alpha: initial dustbin score.
        temperature: fixed divisor of the scores (alpha is not divided).
        gradient: ``unrolled`` or ``implicit`` (see :class:`StrictDS`'s base).
    """

    has_dustbin: ClassVar[bool] = True

    def __init__(
        self, iterations: int = 100, init_alpha: float = 1.0, temperature: float = 1.0, gradient: str = "implicit"
    ) -> None:
        super().__init__(iterations, temperature, gradient)
        self.alpha = nn.Parameter(torch.tensor(float(init_alpha)))

    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        m, n = scores.shape[1:]
        neg = large_negative(scores.dtype)
        alpha = self.alpha.to(scores.dtype)
        num_rows, num_cols = _real_counts(row_mask, col_mask, scores.dtype)
        inner = _masked_kernel(scores, row_mask, col_mask, self.temperature)
        dust_col = torch.where(row_mask, alpha, neg)  # (P, m)
        dust_row = torch.where(col_mask, alpha, neg)  # (P, n)
        corner = torch.where(num_rows + num_cols > 0, alpha, neg)  # (P,)
        log_kernel = _with_dustbin(inner, dust_col, dust_row, corner)
        norm = -torch.log((num_rows + num_cols).clamp_min(1))  # (P,)
        # real rows / columns 1 each, dustbin row n', dustbin column m', all / (m' + n')
        real_mu = torch.where(row_mask, norm[:, None], neg)
        real_nu = torch.where(col_mask, norm[:, None], neg)
        log_mu = torch.cat([real_mu, (_safe_log(num_cols) + norm)[:, None]], dim=1)
        log_nu = torch.cat([real_nu, (_safe_log(num_rows) + norm)[:, None]], dim=1)
        log_plan = self._sinkhorn(log_kernel, log_mu, log_nu) - norm[:, None, None]
        return _assemble(
            log_plan[:, :m, :n], log_plan[:, :m, n], log_plan[:, m, :n], log_plan[:, m, n],
            row_mask, col_mask, True, scores,
        )

    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        return assignment_nll(assignment, gt_col, gt_row, unmatched_rows=True, unmatched_cols=True)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, alpha={self.alpha.detach().item():.3g}"


@AXES["formulation"].register("random")
class RandomAssignment(FineFormulation):
    """Chance at the fine level: each real row takes one uniformly random real column.

    Each chosen entry's weight is a second uniform draw in (0, 1], so a cap on the correspondences per sample
    (``max_correspondences``) keeps a random subset; its ``scores`` are these weights too, so a cap that ranks
    by score keeps a random subset as well: nothing learned ranks chance's matches. The patch pairs of one
    image / cloud pair draw from a CPU generator seeded with ``(seed, pair seed)``, so chance on a pair is the
    same whatever batch it comes in; without pair seeds, every call draws from ``seed`` alone. Loss: 0
    (nothing to learn).
    """

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.seed = seed

    def _draws(self, shape: tuple[int, ...], pair_seeds: Tensor | None, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """(P, m, n) column noise and (P, m) confidences, drawn per image / cloud pair."""
        if pair_seeds is None:
            generator = torch.Generator().manual_seed(self.seed)
            return torch.rand(shape, generator=generator, dtype=dtype), 1 - torch.rand(shape[:2], generator=generator, dtype=dtype)
        noise = torch.empty(shape, dtype=dtype)
        confidence = torch.empty(shape[:2], dtype=dtype)
        seeds = pair_seeds.cpu()
        for key in torch.unique(seeds).tolist():
            rows = torch.nonzero(seeds == key).squeeze(1)
            generator = torch.Generator().manual_seed(self.seed * 2**32 + int(key))
            noise[rows] = torch.rand((len(rows), *shape[1:]), generator=generator, dtype=dtype)
            confidence[rows] = 1 - torch.rand((len(rows), shape[1]), generator=generator, dtype=dtype)
        return noise, confidence

    def forward(
        self, scores: Tensor, row_mask: Tensor, col_mask: Tensor, pair_seeds: Tensor | None = None
    ) -> FineAssignment:
        entry = row_mask[:, :, None] & col_mask[:, None, :]
        noise, confidence = self._draws(tuple(scores.shape), pair_seeds, scores.dtype)
        noise, confidence = noise.to(scores.device), confidence.to(scores.device)
        selected = torch.zeros_like(entry)
        if scores.shape[2] > 0:
            selected.scatter_(2, torch.where(entry, noise, -1.0).argmax(2, keepdim=True), True)
        selected &= entry
        weights = selected * confidence[:, :, None]
        return _assemble_hard(selected, weights, row_mask, col_mask, weights)

    def loss(self, assignment: FineAssignment, gt_col: Tensor, gt_row: Tensor) -> Tensor:
        return assignment.weights.new_zeros(())


# ----------------------------------------------------------------------------------------------------------
# readers shared by every formulation


def extract_matches(
    assignment: FineAssignment, threshold: float, reject_dustbin_rows: bool = True, mutual: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The extraction rule on a full plan: each real row's best real column, kept when its weight is high
    enough. The step extracts from the local assignment's top-k slice instead
    (:class:`dmm_align.models.matching.extraction.BestPerRow`), which gives the same matches on an unrefined
    assignment (``tests/test_matcher.py``); this full-plan form is the reference for that and for the
    benchmarks.

    A row's best entry (largest inner ``log_assignment``) is kept when it is a real entry, its weight is
    > 0 and >= ``threshold``, with a dustbin and ``reject_dustbin_rows`` it beats the row's dustbin mass
    and, with ``mutual``, the row is also its column's best row (SuperGlue's mutual check on the plan).

    Args:
        assignment: a formulation's output.
        threshold: minimal weight.
        reject_dustbin_rows: drop rows whose dustbin mass exceeds their best entry. Off, the dustbin still
            lowers the weights it takes mass from, so a ranking by weight keeps the rows it claims least.
        mutual: keep only mutual best entries, at most one row per column. A transport plan whose rows
            outnumber its columns spreads a point's mass over several pixels; the mutual check keeps the
            pixel that point is surest of. Hard mutual formulations (mutual top-1) are unchanged by it.

    Returns:
        row: (K,) row index in its patch pair.
        col: (K,) column index in its patch pair.
        patch: (K,) patch pair index.
        weight: (K,) the match weight (differentiable).

    Example:
        >>> scores = torch.tensor([[[5.0, 0.0], [0.0, 0.0]]])
        >>> out = PartialDSDustbin(iterations=20)(scores, torch.ones(1, 2, dtype=torch.bool),
        ...                                      torch.ones(1, 2, dtype=torch.bool))
        >>> row, col, patch, weight = extract_matches(out, 0.5)
        >>> row.tolist(), col.tolist()
        ([0], [0])
    """
    num_rows, num_cols = assignment.num_rows, assignment.num_cols
    la = assignment.log_assignment
    if num_cols == 0:
        empty = assignment.row_mask.new_zeros(0, dtype=torch.long)
        return empty, empty, empty, assignment.weights.new_zeros(0)
    best_log, best_col = la[:, :num_rows, :num_cols].max(dim=2)  # (P, m)
    weight = assignment.weights.gather(2, best_col[:, :, None]).squeeze(2)  # (P, m)
    keep = assignment.row_mask & assignment.col_mask.gather(1, best_col)
    keep = keep & (weight > 0) & (weight >= threshold)
    if assignment.has_dustbin and reject_dustbin_rows:
        keep = keep & (best_log > la[:, :num_rows, num_cols])
    if mutual:
        best_row = la[:, :num_rows, :num_cols].argmax(dim=1)  # (P, n)
        rows = torch.arange(num_rows, device=best_col.device)
        keep = keep & (best_row.gather(1, best_col) == rows)
    patch, row = keep.nonzero(as_tuple=True)
    return row, best_col[patch, row], patch, weight[patch, row]


def topk_candidates(
    assignment: FineAssignment, scores: Tensor, k: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each row's k best columns (by the inner ``log_assignment``) for the next stage.

    When a row has fewer than k real columns the rest are padding: index 0, logit ``-inf``, weight 0; a
    candidate is real iff its logit is finite (padded rows have only ``-inf`` logits). Real entries that a
    hard formulation did not select tie at the bottom of the ranking.

    Args:
        assignment: a formulation's output.
        scores: (P, m, n) the formulation's input scores (the logits handed on).
        k: candidates per row.

    Returns:
        index: (P, m, k) long candidate columns, best first.
        logits: (P, m, k) their scores.
        weights: (P, m, k) their weights.
        dustbin: (P, m) each row's dustbin (unmatched) mass in [0, 1], 0 on padded rows.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    num_rows, num_cols = scores.shape[1:]
    entry = assignment.entry_mask
    dustbin = assignment.row_dustbin.exp()
    inner = assignment.log_assignment[:, :num_rows, :num_cols]
    neg = large_negative(scores.dtype)
    # real entries rank above padding even where a hard formulation gave them log 0 = -inf
    key = torch.where(entry, inner.clamp_min(neg / 2), neg).detach()
    take = min(k, num_cols)
    index = key.topk(take, dim=2).indices  # (P, m, take)
    real = entry.gather(2, index)
    logits = torch.where(real, scores.gather(2, index), float("-inf"))
    weights = torch.where(real, assignment.weights.gather(2, index), 0.0)
    if take < k:
        pad = k - take
        index = F.pad(index, (0, pad))
        logits = F.pad(logits, (0, pad), value=float("-inf"))
        weights = F.pad(weights, (0, pad))
    return index, logits, weights, dustbin
