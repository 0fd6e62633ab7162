"""Fine formulations: marginals, stability, gradients, losses, mutual top-k, extraction and candidates."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import functional_call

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

SINKHORN = {
    "strict": lambda: StrictDS(iterations=100),
    "partial": lambda: PartialDS(iterations=100),
    "dustbin": lambda: PartialDSDustbin(iterations=100),
}
ALL = {**SINKHORN, "mutual_topk": lambda: MutualTopK(k=1, threshold=0.75)}


def _masks(num_pairs: int, m: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random padding masks: pair 0 fully real, pair 1 fully padded, the others random (>= 2 real each)."""
    gen = torch.Generator().manual_seed(seed)
    row_mask = torch.rand(num_pairs, m, generator=gen) > 0.3
    col_mask = torch.rand(num_pairs, n, generator=gen) > 0.3
    row_mask[:, :2] = True
    col_mask[:, :2] = True
    row_mask[0], col_mask[0] = True, True
    row_mask[1], col_mask[1] = False, False
    return row_mask, col_mask


def _ground_truth(
    row_mask: torch.Tensor, col_mask: torch.Tensor, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A random one-to-one GT per pair, leaving some real rows and columns unmatched."""
    gen = torch.Generator().manual_seed(seed)
    num_pairs, m = row_mask.shape
    n = col_mask.shape[1]
    gt_col = torch.full((num_pairs, m), n, dtype=torch.long)
    gt_row = torch.full((num_pairs, n), m, dtype=torch.long)
    for p in range(num_pairs):
        rows = torch.nonzero(row_mask[p]).flatten()
        cols = torch.nonzero(col_mask[p]).flatten()
        rows = rows[torch.randperm(len(rows), generator=gen)]
        cols = cols[torch.randperm(len(cols), generator=gen)]
        count = max(min(len(rows), len(cols)) - 1, 0)
        gt_col[p, rows[:count]] = cols[:count]
        gt_row[p, cols[:count]] = rows[:count]
    return gt_col, gt_row


def _inner_sums(out: FineAssignment) -> tuple[torch.Tensor, torch.Tensor]:
    inner = out.log_assignment[:, : out.num_rows, : out.num_cols].exp()
    return inner.sum(2), inner.sum(1)


# ----------------------------------------------------------------------------------------------------------
# marginals


@pytest.mark.parametrize("shape", [(10, 6), (6, 9), (7, 7)])
def test_strict_ds_marginals(shape: tuple[int, int]) -> None:
    m, n = shape
    row_mask, col_mask = _masks(5, m, n)
    scores = torch.randn(5, m, n, generator=torch.Generator().manual_seed(1)) * 2
    out = StrictDS(iterations=100)(scores, row_mask, col_mask)
    row_sum, col_sum = _inner_sums(out)
    rows_real, cols_real = row_mask.sum(1, keepdim=True).float(), col_mask.sum(1, keepdim=True).float()
    mass = torch.minimum(rows_real, cols_real)
    want_row = (mass / rows_real.clamp_min(1)).expand_as(row_sum)
    want_col = (mass / cols_real.clamp_min(1)).expand_as(col_sum)
    torch.testing.assert_close(row_sum[row_mask], want_row[row_mask], atol=1e-3, rtol=0)
    torch.testing.assert_close(col_sum[col_mask], want_col[col_mask], atol=1e-3, rtol=0)
    # the smaller side of a real block is a proper distribution per element
    smaller = row_sum[0] if m <= n else col_sum[0]
    torch.testing.assert_close(smaller, torch.ones_like(smaller), atol=1e-3, rtol=0)
    assert (out.weights[~out.entry_mask] == 0).all()


def _partial_mass(formulation: PartialDS, row_mask: torch.Tensor, col_mask: torch.Tensor) -> torch.Tensor:
    """(P,) the total mass s = sigmoid(mass_logit) * min(m', n') of each pair."""
    capacity = torch.minimum(row_mask.sum(1), col_mask.sum(1)).float()
    return torch.sigmoid(formulation.mass_logit.detach()) * capacity


def test_partial_ds_marginals_at_most_one_and_total_mass() -> None:
    row_mask, col_mask = _masks(6, 9, 7)
    scores = torch.randn(6, 9, 7, generator=torch.Generator().manual_seed(2)) * 3  # peaked: rows saturate
    formulation = PartialDS(iterations=200, init_mass=0.9)
    out = formulation(scores, row_mask, col_mask)
    row_sum, col_sum = _inner_sums(out)
    assert row_sum.max() <= 1 + 1e-3 and col_sum.max() <= 1 + 1e-3
    assert row_sum[row_mask].max() > 0.99  # the constraint is active somewhere, not trivially met
    torch.testing.assert_close(row_sum.sum(1), _partial_mass(formulation, row_mask, col_mask), atol=1e-4, rtol=0)
    # without a dustbin the last column / row hold the unmatched mass, the corner is empty
    unmatched = out.row_dustbin.exp()
    expected = (1 - row_sum).clamp_min(1e-6)
    torch.testing.assert_close(unmatched[row_mask], expected[row_mask], atol=1e-5, rtol=0)
    assert torch.isneginf(out.log_assignment[:, -1, -1]).all()


def test_partial_ds_ignores_the_absolute_score_level() -> None:
    """The total mass fixes the level: adding a constant to a pair's scores changes nothing."""
    row_mask, col_mask = _masks(4, 6, 5, seed=3)
    scores = torch.randn(4, 6, 5, generator=torch.Generator().manual_seed(3))
    formulation = PartialDS(iterations=50)
    low, high = formulation(scores - 6.0, row_mask, col_mask), formulation(scores + 6.0, row_mask, col_mask)
    torch.testing.assert_close(low.weights, high.weights, atol=1e-5, rtol=0)


def test_partial_ds_equal_scores_spread_the_mass_evenly() -> None:
    """Equal scores give every entry s / (m' n'): row mass init_mass * min(m', n') / m', below 1."""
    for num_points in (3, 8, 64):
        row_mask = torch.ones(1, 4, dtype=torch.bool)
        col_mask = torch.ones(1, num_points, dtype=torch.bool)
        out = PartialDS(iterations=10, init_mass=0.5)(torch.zeros(1, 4, num_points), row_mask, col_mask)
        row_sum, _ = _inner_sums(out)
        want = 0.5 * min(4, num_points) / 4
        torch.testing.assert_close(row_sum, torch.full_like(row_sum, want), atol=1e-5, rtol=0)


def _equal_scores_gradient(gt_col: list[int], init_mass: float = 0.5) -> tuple[torch.Tensor, PartialDS]:
    """The loss gradient on zero scores (no row near 1) of 2 rows x 64 points with the given GT columns."""
    num_points = 64
    formulation = PartialDS(iterations=20, init_mass=init_mass)
    scores = torch.zeros(1, 2, num_points, requires_grad=True)
    out = formulation(scores, torch.ones(1, 2, dtype=torch.bool), torch.ones(1, num_points, dtype=torch.bool))
    gt_row = torch.full((1, num_points), 2)
    for row, col in enumerate(gt_col):
        if col < num_points:
            gt_row[0, col] = row
    formulation.loss(out, torch.tensor([gt_col]), gt_row).backward()
    return scores.grad[0], formulation


def test_partial_ds_points_of_a_row_compete_before_it_saturates() -> None:
    """Below saturation the GT terms raise the GT entries and lower every other entry of their rows."""
    grad, _ = _equal_scores_gradient([3, 5])
    gt = torch.zeros_like(grad, dtype=torch.bool)
    gt[0, 3] = gt[1, 5] = True
    assert (grad[gt] < 0).all() and (grad[~gt] > 0).all()


def test_partial_ds_unmatched_rows_pull_their_scores_down_at_init() -> None:
    """The unmatched-mass term of a GT-unmatched row has a gradient at initialization (no dead zone)."""
    grad, formulation = _equal_scores_gradient([3, 64], init_mass=0.25)
    assert grad[0, 3] < 0  # descending raises the GT entry of the matched row
    assert (grad[1] > 0).all()  # and lowers every score of the unmatched row
    assert formulation.mass_logit.grad is not None and formulation.mass_logit.grad != 0


def test_partial_ds_saturated_unmatched_row_still_pulls_its_scores_down() -> None:
    """A GT-unmatched row held at sum 1 by its constraint gets a gradient, bounded like an NLL's."""
    formulation = PartialDS(iterations=200, init_mass=0.9)
    scores = torch.zeros(1, 3, 4)
    scores[0, 2] = 8.0  # row 2 wants far more than one unit of mass
    scores.requires_grad_()
    out = formulation(scores, torch.ones(1, 3, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool))
    row_sum, _ = _inner_sums(out)
    assert row_sum[0, 2] > 1 - 1e-4  # saturated
    gt_col, gt_row = torch.tensor([[0, 1, 4]]), torch.tensor([[0, 1, 3, 3]])
    formulation.loss(out, gt_col, gt_row).backward()
    assert (scores.grad[0, 2] > 0).all() and scores.grad[0, 2].sum() <= 1


def test_partial_ds_rejects_an_infeasible_mass() -> None:
    for mass in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="init_mass"):
            PartialDS(init_mass=mass)


def test_dustbin_marginals() -> None:
    row_mask, col_mask = _masks(6, 9, 7)
    scores = torch.randn(6, 9, 7, generator=torch.Generator().manual_seed(3)) * 2
    out = PartialDSDustbin(iterations=100)(scores, row_mask, col_mask)
    row_sum, col_sum = _inner_sums(out)
    row_total = row_sum + out.row_dustbin.exp()
    col_total = col_sum + out.col_dustbin.exp()
    torch.testing.assert_close(row_total[row_mask], torch.ones_like(row_total[row_mask]), atol=1e-3, rtol=0)
    torch.testing.assert_close(col_total[col_mask], torch.ones_like(col_total[col_mask]), atol=1e-3, rtol=0)
    assert torch.isneginf(out.row_dustbin[~row_mask]).all()
    assert torch.isneginf(out.col_dustbin[~col_mask]).all()


# ----------------------------------------------------------------------------------------------------------
# stability


def _check_finite(out: FineAssignment) -> None:
    la = out.log_assignment
    assert not torch.isnan(la).any() and not torch.isposinf(la).any()
    assert torch.isfinite(out.weights).all()
    assert (out.weights >= 0).all() and (out.weights <= 1 + 1e-4).all()
    assert (out.weights[~out.entry_mask] == 0).all()
    assert torch.isneginf(la[:, : out.num_rows][~out.row_mask]).all()
    assert torch.isneginf(la[:, :, : out.num_cols].transpose(1, 2)[~out.col_mask]).all()


@pytest.mark.parametrize("name", list(ALL))
def test_large_logits_finite_outputs_and_gradients(name: str) -> None:
    formulation: FineFormulation = ALL[name]()
    row_mask, col_mask = _masks(4, 8, 6)
    gt_col, gt_row = _ground_truth(row_mask, col_mask)
    scores = (torch.randn(4, 8, 6, generator=torch.Generator().manual_seed(4)) * 1e4).requires_grad_()
    out = formulation(scores, row_mask, col_mask)
    _check_finite(out)
    if name != "mutual_topk":  # Sinkhorn outputs are finite on every real entry
        assert torch.isfinite(out.log_assignment[:, :-1, :-1][out.entry_mask]).all()
    loss = formulation.loss(out, gt_col, gt_row)
    assert torch.isfinite(loss)
    inner = torch.where(out.entry_mask, out.log_assignment[:, :-1, :-1], 0)
    (loss + out.weights.sum() + inner.sum()).backward()
    assert torch.isfinite(scores.grad).all()
    if isinstance(formulation, PartialDSDustbin):
        assert torch.isfinite(formulation.alpha.grad)


@pytest.mark.parametrize("name", list(ALL))
def test_fully_padded_patch(name: str) -> None:
    formulation: FineFormulation = ALL[name]()
    row_mask = torch.zeros(2, 5, dtype=torch.bool)
    col_mask = torch.zeros(2, 4, dtype=torch.bool)
    row_mask[0, :3] = True
    col_mask[0, :2] = True
    scores = torch.rand(2, 5, 4, requires_grad=True)
    out = formulation(scores, row_mask, col_mask)
    _check_finite(out)
    assert (out.weights[1] == 0).all()
    gt_col = torch.full((2, 5), 4)
    gt_row = torch.full((2, 4), 5)
    gt_col[0, 0], gt_row[0, 0] = 0, 0
    loss = formulation.loss(out, gt_col, gt_row)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(scores.grad).all()
    row, col, patch, weight = extract_matches(out, 0.0)
    assert (patch == 0).all()


# ----------------------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("name", list(SINKHORN))
def test_gradcheck(name: str) -> None:
    torch.manual_seed(5)
    # 15 iterations are far from converged: the unrolled gradient is the derivative of what runs
    formulation = {
        "strict": lambda: StrictDS(iterations=15, gradient="unrolled"),
        "partial": lambda: PartialDS(iterations=15),
        "dustbin": lambda: PartialDSDustbin(iterations=15, init_alpha=0.5, gradient="unrolled"),
    }[name]().double()
    row_mask = torch.tensor([[True, True, True, True, False], [True, True, True, False, False]])
    col_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    gt_col = torch.tensor([[1, 4, 0, 4, 4], [4, 0, 4, 4, 4]])
    gt_row = torch.tensor([[2, 0, 5, 5], [1, 5, 5, 5]])
    scores = torch.randn(2, 5, 4, dtype=torch.float64, requires_grad=True)
    alpha = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)

    def run(scores: torch.Tensor, alpha: torch.Tensor) -> tuple[torch.Tensor, ...]:
        params = {"alpha": alpha} if name == "dustbin" else {}
        out = functional_call(formulation, params, (scores, row_mask, col_mask))
        la = out.log_assignment
        finite = torch.where(torch.isfinite(la), la, 0.0)
        return out.weights, finite, formulation.loss(out, gt_col, gt_row)

    assert torch.autograd.gradcheck(run, (scores, alpha), eps=1e-6, atol=1e-5)


IMPLICIT = {
    "strict": lambda gradient, iterations: StrictDS(iterations=iterations, gradient=gradient),
    "dustbin": lambda gradient, iterations: PartialDSDustbin(iterations=iterations, gradient=gradient),
}


@pytest.mark.parametrize("name", list(IMPLICIT))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_implicit_gradient_is_the_unrolled_one_once_converged(name: str, dtype: torch.dtype) -> None:
    row_mask, col_mask = _masks(5, 9, 7, seed=3)
    scores = 2.0 * torch.randn(5, 9, 7, dtype=dtype, generator=torch.Generator().manual_seed(3))
    upstream = torch.randn(5, 10, 8, dtype=dtype, generator=torch.Generator().manual_seed(4))
    outputs, gradients = [], []
    for gradient in ("unrolled", "implicit"):
        formulation = IMPLICIT[name](gradient, 300).to(dtype)
        x = scores.clone().requires_grad_(True)
        log_assignment = formulation(x, row_mask, col_mask).log_assignment
        loss = torch.where(torch.isfinite(log_assignment), log_assignment * upstream, 0.0).sum()
        gradients.append(torch.autograd.grad(loss, [x, *formulation.parameters()]))
        outputs.append(log_assignment)
    # the same iterations forward, in scaling form for the implicit gradient: equal to rounding
    tolerance = 1e-5 if dtype == torch.float32 else 1e-10
    real = torch.isfinite(outputs[0])
    assert torch.equal(real, torch.isfinite(outputs[1]))
    assert torch.allclose(outputs[0][real].exp(), outputs[1][real].exp(), rtol=0, atol=tolerance)
    for unrolled, implicit in zip(*gradients):
        assert torch.isfinite(implicit).all()
        assert (unrolled - implicit).norm() <= tolerance * unrolled.norm()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scaling_sinkhorn_is_the_log_space_one(dtype: torch.dtype) -> None:
    from dmm_align.models.matching.formulations import large_negative, log_sinkhorn, scaling_sinkhorn

    row_mask, col_mask = _masks(6, 12, 9, seed=7)  # a fully real pair, a fully padded one, random padding
    neg = large_negative(dtype)
    scores = 4.0 * torch.randn(6, 12, 9, dtype=dtype, generator=torch.Generator().manual_seed(7))
    log_kernel = torch.where(row_mask[:, :, None] & col_mask[:, None, :], scores, neg)
    rows, cols = row_mask.sum(1, keepdim=True).to(dtype), col_mask.sum(1, keepdim=True).to(dtype)
    mass = torch.minimum(rows, cols).clamp_min(1)
    log_mu = torch.where(row_mask, (mass / rows.clamp_min(1)).log(), neg)
    log_nu = torch.where(col_mask, (mass / cols.clamp_min(1)).log(), neg)
    for iterations in (1, 5, 100):
        reference = log_sinkhorn(log_kernel, log_mu, log_nu, iterations)
        scaled = scaling_sinkhorn(log_kernel, log_mu, log_nu, iterations)
        assert scaled is not None and scaled.dtype == dtype and torch.isfinite(scaled).all()
        real = row_mask[:, :, None] & col_mask[:, None, :]
        atol = 1e-5 if dtype == torch.float32 else 1e-12
        assert torch.allclose(scaled[real].exp(), reference[real].exp(), rtol=0, atol=atol)
        assert (scaled[~real] < neg / 2).all()  # padding stays near large_negative, as in the log space


def test_scaling_sinkhorn_gives_way_to_the_log_space_where_a_column_underflows() -> None:
    from dmm_align.models.matching.formulations import scaling_sinkhorn, sinkhorn_without_graph, log_sinkhorn

    # column 1 lies 2000 below column 0 in every row: exp underflows even in float64
    log_kernel = torch.tensor([[[0.0, -2000.0], [0.5, -2000.0]]])
    log_half = torch.full((1, 2), math.log(0.5))
    assert scaling_sinkhorn(log_kernel, log_half, log_half, 10) is None
    fallback = sinkhorn_without_graph(log_kernel, log_half, log_half, 10)
    assert torch.equal(fallback, log_sinkhorn(log_kernel, log_half, log_half, 10))



@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_scaling_partial_sinkhorn_is_the_log_space_one_with_its_gradient(dtype: torch.dtype) -> None:
    from dmm_align.models.matching.formulations import large_negative, log_partial_sinkhorn, scaling_partial_sinkhorn

    row_mask, col_mask = _masks(6, 12, 9, seed=11)  # a fully real pair, a fully padded one, random padding
    real = row_mask[:, :, None] & col_mask[:, None, :]
    scores = (4.0 * torch.randn(6, 12, 9, dtype=dtype, generator=torch.Generator().manual_seed(11))).requires_grad_()
    mass_logit = torch.tensor(0.3, dtype=dtype, requires_grad=True)
    capacity = torch.minimum(row_mask.sum(1), col_mask.sum(1)).clamp_min(1).to(dtype)
    # gradients of a loss on the pairs with real entries (a pair without rows or columns has no loss)
    plan_weight = torch.randn(6, 12, 9, dtype=dtype, generator=torch.Generator().manual_seed(12)) * real
    demand_weight = torch.randn(6, 12, dtype=dtype, generator=torch.Generator().manual_seed(13)) * real.any(2)
    tolerance = 1e-5 if dtype == torch.float32 else 1e-11
    for iterations in (1, 5, 100):
        log_kernel = torch.where(real, scores, large_negative(dtype))
        log_mass = torch.nn.functional.logsigmoid(mass_logit) + capacity.log()
        outputs, gradients = [], []
        for solve in (log_partial_sinkhorn, scaling_partial_sinkhorn):
            result = solve(log_kernel, log_mass, iterations)
            assert result is not None
            plan, demand = result
            assert plan.dtype == dtype and demand.dtype == dtype
            loss = (plan * plan_weight).sum() + (torch.where(real.any(2), demand, 0.0) * demand_weight).sum()
            gradients.append(torch.autograd.grad(loss, (scores, mass_logit), retain_graph=True))
            outputs.append((plan, demand))
        (plan, demand), (scaled_plan, scaled_demand) = outputs
        assert torch.allclose(scaled_plan[real].exp(), plan[real].exp(), rtol=0, atol=tolerance)
        rows = real.any(2)
        assert torch.allclose(scaled_demand[rows], demand[rows], rtol=tolerance, atol=tolerance)
        for reference, scaled in zip(*gradients):
            assert torch.isfinite(scaled).all()
            assert (reference - scaled).norm() <= 10 * tolerance * reference.norm()


def test_scaling_partial_sinkhorn_gradient_passes_gradcheck() -> None:
    """The hand-written reverse pass against finite differences, padding and clamped rows included."""
    from dmm_align.models.matching.formulations import large_negative, scaling_partial_sinkhorn

    row_mask, col_mask = _masks(3, 5, 4, seed=3)
    real = row_mask[:, :, None] & col_mask[:, None, :]
    scores = 2.0 * torch.randn(3, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    capacity = torch.minimum(row_mask.sum(1), col_mask.sum(1)).clamp_min(1).to(torch.float64)
    log_mass = (torch.full((3,), 0.7, dtype=torch.float64).log() + capacity.log()).requires_grad_()
    plan_weight = torch.randn(3, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * real
    rows = real.any(2)

    def loss(scores: torch.Tensor, log_mass: torch.Tensor) -> torch.Tensor:
        result = scaling_partial_sinkhorn(torch.where(real, scores, large_negative(scores.dtype)), log_mass, 7)
        assert result is not None
        plan, demand = result
        return (plan.exp() * plan_weight).sum() + torch.where(rows, demand, 0.0).sigmoid().sum()

    assert torch.autograd.gradcheck(loss, (scores.requires_grad_(), log_mass), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_scaling_partial_sinkhorn_without_graph_gives_the_same_values() -> None:
    from dmm_align.models.matching.formulations import large_negative, scaling_partial_sinkhorn

    row_mask, col_mask = _masks(4, 8, 6, seed=5)
    real = row_mask[:, :, None] & col_mask[:, None, :]
    scores = 3.0 * torch.randn(4, 8, 6, generator=torch.Generator().manual_seed(5))
    log_kernel = torch.where(real, scores, large_negative(scores.dtype))
    log_mass = torch.full((4,), math.log(2.0))
    with torch.no_grad():
        plain = scaling_partial_sinkhorn(log_kernel, log_mass, 20)
    recorded = scaling_partial_sinkhorn(log_kernel.requires_grad_(), log_mass, 20)
    assert plain is not None and recorded is not None
    assert all(torch.equal(a, b) for a, b in zip(plain, recorded))
    assert recorded[0].requires_grad and not plain[0].requires_grad


def test_partial_sinkhorn_gives_way_to_the_log_space_where_a_column_underflows() -> None:
    from dmm_align.models.matching.formulations import log_partial_sinkhorn, partial_sinkhorn, scaling_partial_sinkhorn

    # column 1 lies 2000 below column 0 in every row: its sum underflows even in float64
    log_kernel = torch.tensor([[[0.0, -2000.0], [0.5, -2000.0]]])
    log_mass = torch.tensor([math.log(1.5)])
    assert scaling_partial_sinkhorn(log_kernel, log_mass, 10) is None
    fallback = partial_sinkhorn(log_kernel, log_mass, 10)
    reference = log_partial_sinkhorn(log_kernel, log_mass, 10)
    assert all(torch.equal(a, b) for a, b in zip(fallback, reference))

def test_implicit_gradient_passes_gradcheck_on_a_converged_plan() -> None:
    row_mask = torch.tensor([[True, True, True, True, False], [True, True, True, False, False]])
    col_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    formulation = PartialDSDustbin(iterations=400, init_alpha=0.5, gradient="implicit").double()
    scores = torch.randn(2, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(5))

    def run(scores: torch.Tensor) -> torch.Tensor:
        log_assignment = formulation(scores, row_mask, col_mask).log_assignment
        return torch.where(torch.isfinite(log_assignment), log_assignment, 0.0)

    assert torch.autograd.gradcheck(run, (scores.requires_grad_(True),), eps=1e-6, atol=1e-5)


def test_sinkhorn_gradient_setting_is_checked() -> None:
    with pytest.raises(ValueError, match="gradient must be one of"):
        StrictDS(gradient="adjoint")
    with pytest.raises(ValueError, match=r"PartialDS: gradient must be one of \('unrolled',\)"):
        PartialDS(gradient="implicit")


# ----------------------------------------------------------------------------------------------------------
# losses


@pytest.mark.parametrize("name", list(SINKHORN))
def test_sinkhorn_losses_train_toward_ground_truth(name: str) -> None:
    torch.manual_seed(6)
    formulation = {
        "strict": lambda: StrictDS(iterations=30),
        "partial": lambda: PartialDS(iterations=30),
        "dustbin": lambda: PartialDSDustbin(iterations=30),
    }[name]()
    row_mask, col_mask = _masks(4, 8, 6, seed=6)
    row_mask[1, :3], col_mask[1, :3] = True, True  # give the padded pair a small real block too
    gt_col, gt_row = _ground_truth(row_mask, col_mask, seed=6)
    scores = torch.nn.Parameter(0.1 * torch.randn(4, 8, 6))
    optimizer = torch.optim.Adam([scores, *formulation.parameters()], lr=0.2)
    first = None
    for _ in range(200):
        loss = formulation.loss(formulation(scores, row_mask, col_mask), gt_col, gt_row)
        first = loss.item() if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        out = formulation(scores, row_mask, col_mask)
        final = float(formulation.loss(out, gt_col, gt_row))
    assert final < 0.5 * first
    matched = row_mask & (gt_col < 6)
    best = out.log_assignment[:, :8, :6].argmax(2)
    assert (best[matched] == gt_col[matched]).all()
    row, col, patch, _ = extract_matches(out, 0.3)
    extracted = set(zip(patch.tolist(), row.tolist(), col.tolist()))
    assert {(p, i, int(gt_col[p, i])) for p, i in matched.nonzero().tolist()} <= extracted
    if name == "dustbin":  # GT-unmatched rows go to the dustbin (PartialDS: see its docstring)
        assert len(extracted) == int(matched.sum())


def test_mutual_topk_circle_loss_trains_features() -> None:
    torch.manual_seed(7)
    formulation = MutualTopK(k=1, threshold=0.75)
    row_mask, col_mask = _masks(3, 8, 6, seed=7)
    row_mask[1, :4], col_mask[1, :4] = True, True
    gt_col, gt_row = _ground_truth(row_mask, col_mask, seed=7)
    img = torch.nn.Parameter(torch.randn(3, 8, 16))
    pcd = torch.nn.Parameter(torch.randn(3, 6, 16))
    optimizer = torch.optim.Adam([img, pcd], lr=0.05)

    def cosine() -> torch.Tensor:
        unit = torch.nn.functional.normalize
        return unit(img, dim=-1) @ unit(pcd, dim=-1).transpose(1, 2)

    first = None
    for _ in range(150):
        loss = formulation.loss(formulation(cosine(), row_mask, col_mask), gt_col, gt_row)
        first = loss.item() if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        out = formulation(cosine(), row_mask, col_mask)
        final = float(formulation.loss(out, gt_col, gt_row))
    assert final < 0.5 * first
    row, col, patch, _ = extract_matches(out, 0.75)
    matched = row_mask & (gt_col < 6)
    assert (gt_col[patch, row] == col).all() and len(row) == int(matched.sum())


def test_loss_rejects_inconsistent_ground_truth() -> None:
    row_mask = torch.ones(1, 3, dtype=torch.bool)
    col_mask = torch.tensor([[True, True, False]])
    out = StrictDS(iterations=5)(torch.randn(1, 3, 3), row_mask, col_mask)
    with pytest.raises(ValueError, match="fine GT"):
        StrictDS().loss(out, torch.tensor([[2, 3, 3]]), torch.tensor([[3, 3, 3]]))  # row 0 -> padded column
    with pytest.raises(ValueError, match="fine GT"):
        StrictDS().loss(out, torch.tensor([[-1, 3, 3]]), torch.tensor([[3, 3, 3]]))


# ----------------------------------------------------------------------------------------------------------
# mutual top-k


def _hand_built() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    cosine = torch.tensor(
        [
            [0.90, 0.80, 0.10, 0.00, 0.99],
            [0.85, 0.70, 0.20, 0.10, 0.99],
            [0.10, 0.20, 0.76, 0.74, 0.99],
        ]
    )[None]
    row_mask = torch.ones(1, 3, dtype=torch.bool)
    col_mask = torch.tensor([[True, True, True, True, False]])  # the padded column would win everything
    return cosine, row_mask, col_mask


@pytest.mark.parametrize(
    ("k", "threshold", "expected"),
    [
        (1, 0.75, {(0, 0), (2, 2)}),
        (1, 0.80, {(0, 0)}),
        (1, 0.90, {(0, 0)}),  # cos == threshold is kept
        (2, 0.75, {(0, 0), (0, 1), (1, 0), (2, 2)}),
        (2, 0.50, {(0, 0), (0, 1), (1, 0), (1, 1), (2, 2), (2, 3)}),
    ],
)
def test_mutual_topk_hand_built(k: int, threshold: float, expected: set[tuple[int, int]]) -> None:
    cosine, row_mask, col_mask = _hand_built()
    out = MutualTopK(k=k, threshold=threshold)(cosine, row_mask, col_mask)
    pairs = {tuple(ij) for ij in torch.nonzero(out.weights[0] > 0).tolist()}
    assert pairs == expected
    for i, j in expected:
        assert out.weights[0, i, j] == cosine[0, i, j]
    assert torch.isneginf(out.log_assignment[0, :, 4]).all()
    expected_unmatched = (1 - out.weights[0].sum(1)).clamp_min(1e-6)
    torch.testing.assert_close(out.row_dustbin[0].exp(), expected_unmatched)


# ----------------------------------------------------------------------------------------------------------
# extraction and candidates


def _assignment(weights: torch.Tensor, row_mask: torch.Tensor, col_mask: torch.Tensor, dustbin: torch.Tensor,
                has_dustbin: bool) -> FineAssignment:
    """A hand-built assignment following the convention: padded = -inf, last column = row dustbin mass."""
    num_pairs, m, n = weights.shape
    la = torch.full((num_pairs, m + 1, n + 1), float("-inf"))
    entry = row_mask[:, :, None] & col_mask[:, None, :]
    la[:, :m, :n] = torch.where(entry, weights.log(), float("-inf"))
    la[:, :m, n] = torch.where(row_mask, dustbin.log(), float("-inf"))
    return FineAssignment(la, torch.where(entry, weights, 0.0), row_mask, col_mask, has_dustbin)


def test_extract_matches_rules() -> None:
    weights = torch.tensor(
        [
            [0.60, 0.10, 0.05, 0.90],  # best real entry col 0 (col 3 is padded)
            [0.20, 0.15, 0.10, 0.00],  # best 0.20 < threshold 0.3
            [0.10, 0.40, 0.05, 0.00],  # best 0.40, but its dustbin mass is 0.45
            [0.95, 0.95, 0.95, 0.95],  # padded row
        ]
    )[None]
    dustbin = torch.tensor([[0.25, 0.55, 0.45, 0.0]])
    row_mask = torch.tensor([[True, True, True, False]])
    col_mask = torch.tensor([[True, True, True, False]])
    row, col, patch, weight = extract_matches(_assignment(weights, row_mask, col_mask, dustbin, True), 0.3)
    assert row.tolist() == [0] and col.tolist() == [0] and patch.tolist() == [0]
    torch.testing.assert_close(weight, torch.tensor([0.60]))
    # without a dustbin, or with the veto off, the unmatched mass does not veto: row 2 is kept
    row, col, patch, weight = extract_matches(_assignment(weights, row_mask, col_mask, dustbin, False), 0.3)
    assert row.tolist() == [0, 2] and col.tolist() == [0, 1]
    row, col, patch, weight = extract_matches(_assignment(weights, row_mask, col_mask, dustbin, True), 0.3, False)
    assert row.tolist() == [0, 2] and col.tolist() == [0, 1]


def test_extract_matches_mutual_keeps_each_columns_best_row() -> None:
    weights = torch.tensor(
        [
            [0.50, 0.10, 0.05],  # best col 0, and col 0's best row
            [0.40, 0.20, 0.05],  # best col 0 too, but col 0 prefers row 0
            [0.05, 0.10, 0.30],  # best col 2, col 2's best row
            [0.05, 0.60, 0.70],  # best col 2 (0.70 beats row 2's 0.30 there): col 2's best is this row
        ]
    )[None]
    row_mask = torch.ones(1, 4, dtype=torch.bool)
    col_mask = torch.tensor([[True, True, True]])
    dustbin = torch.full((1, 4), 1e-3)
    assignment = _assignment(weights, row_mask, col_mask, dustbin, False)
    row, col, _, _ = extract_matches(assignment, 0.0)
    assert row.tolist() == [0, 1, 2, 3] and col.tolist() == [0, 0, 2, 2]
    row, col, _, weight = extract_matches(assignment, 0.0, mutual=True)
    assert row.tolist() == [0, 3] and col.tolist() == [0, 2]
    torch.testing.assert_close(weight, torch.tensor([0.50, 0.70]))


@pytest.mark.parametrize("seed", [0, 1])
def test_mutual_extraction_leaves_mutual_topk_unchanged(seed: int) -> None:
    row_mask, col_mask = _masks(3, 6, 5, seed=seed)
    cosine = torch.rand(3, 6, 5, generator=torch.Generator().manual_seed(seed)) * 2 - 1
    out = MutualTopK(k=1, threshold=0.0)(cosine, row_mask, col_mask)
    plain = extract_matches(out, 0.0)
    mutual = extract_matches(out, 0.0, mutual=True)
    assert len(plain[0]) > 0
    for a, b in zip(plain, mutual):
        torch.testing.assert_close(a, b)


def test_extract_matches_on_formulation_output() -> None:
    scores = torch.full((2, 4, 3), -2.0)
    scores[0, [0, 1, 2], [2, 0, 1]] = 8.0
    scores[1, 0, 0] = 8.0
    row_mask = torch.tensor([[True, True, True, True], [True, True, False, False]])
    col_mask = torch.tensor([[True, True, True], [True, True, False]])
    out = PartialDSDustbin(iterations=50, init_alpha=0.0)(scores, row_mask, col_mask)
    row, col, patch, weight = extract_matches(out, 0.5)
    found = sorted(zip(patch.tolist(), row.tolist(), col.tolist()))
    assert found == [(0, 0, 2), (0, 1, 0), (0, 2, 1), (1, 0, 0)]
    assert (weight > 0.9).all()


def test_topk_candidates() -> None:
    row_mask, col_mask = _masks(3, 6, 5, seed=8)
    col_mask[2] = torch.tensor([True, True, False, False, False])
    scores = torch.randn(3, 6, 5, generator=torch.Generator().manual_seed(8))
    out = PartialDSDustbin(iterations=50)(scores, row_mask, col_mask)
    index, logits, weights, dustbin = topk_candidates(out, scores, 3)
    assert index.shape == logits.shape == weights.shape == (3, 6, 3) and dustbin.shape == (3, 6)
    # best first, weights and logits read from the assignment and the scores
    assert (weights[..., :-1] >= weights[..., 1:]).all()
    real = torch.isfinite(logits)
    torch.testing.assert_close(logits[real], scores.gather(2, index)[real])
    torch.testing.assert_close(weights, out.weights.gather(2, index) * real)
    # pair 2 has 2 real columns: the third candidate is padding, as are all of the padded pair's
    assert real[2][row_mask[2]][:, :2].all() and not real[2, :, 2].any()
    assert not real[1].any() and (weights[1] == 0).all()
    torch.testing.assert_close(dustbin[row_mask], out.row_dustbin.exp()[row_mask])
    assert (dustbin[~row_mask] == 0).all()
    # k above n pads as well
    index, logits, weights, dustbin = topk_candidates(out, scores, 7)
    assert index.shape == (3, 6, 7) and torch.isneginf(logits[..., 5:]).all()


def test_random_assignment_is_one_real_column_per_row() -> None:
    row_mask, col_mask = _masks(4, 6, 5, seed=9)
    scores = torch.zeros(4, 6, 5)
    first = RandomAssignment(seed=3)(scores, row_mask, col_mask)
    again = RandomAssignment(seed=3)(scores, row_mask, col_mask)
    assert torch.equal(first.weights, again.weights)
    has_col = row_mask & col_mask.any(1, keepdim=True)
    assert torch.equal((first.weights > 0).sum(2), has_col.long())
    assert (first.weights[~first.entry_mask] == 0).all() and first.weights.max() <= 1
    row, col, patch, weight = extract_matches(first, 0.0)
    assert len(row) == int(has_col.sum()) and (weight > 0).all()
    assert weight.unique().numel() > 1  # random confidences: a cap per sample keeps a random subset
