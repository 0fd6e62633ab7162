"""Geometry-aware matching-matrix diffusion (paper Sec. 3.3, Table 4's last row): the ``refine`` stage.

The diffused variable is each pixel's local row of the matching matrix: its k candidate points plus the
dustbin, ``p_i in simplex(k + 1)``, represented in [-1, 1] as ``x = 2 p - 1`` (bit-diffusion style). With a
noise schedule ``abar_t`` (cosine or linear over T steps),

    E_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps,

and a denoiser ``f_theta(E_t, G_t, t, E_init)`` that reads, per row, its k + 1 entries: ``E_t``, the
row- and column-stabilized projection of ``E_t`` (one log-space Sinkhorn step over the local submatrix with
its dustbin: rows sum to 1, each point's mass over the patch's rows capped at 1), the initial feature-based
log assignment, and the geometric cues of the current loop round's pose (``G_t``, per candidate entry:
reprojection inconsistency, depth order against the z-buffer, visibility, neighbourhood support).

Training (every refinement round of the step): per row a timestep ``t ~ U{1..T}``, ``x_0`` = the target
(:class:`GroundTruthTarget`: the GT local assignment from the GT pose and query depth, a one-hot over the
k candidates + dustbin, the dustbin where no candidate is the GT point; or :class:`InitialTarget`: the
feature-based E itself, the paper's literal text), and the parameterization's loss
(:class:`X0Prediction`: NLL / focal of the predicted row against the target, as Diff-Reg; or
:class:`EpsPrediction`: MSE of the predicted noise). The geometric cues come from the previous round's pose
(the hinge's: never the GT pose, which would hand the label to the denoiser). The refined slice of the round
is the predicted ``x_0``, so later rounds, the hinge's pose loss and the extraction read it.

Inference (rounds 1..L of the loop, L = ``loop.iterations`` DDIM steps): round 1 starts from the initial E
noised to ``start_step`` (SDEdit) or from pure noise (``from_noise``, Diff-Reg's choice, at T); each round
predicts ``x_0`` from ``E_t`` and the cues of the previous round's pose, takes one deterministic DDIM step to
the next timestep (0 after the last), and writes the predicted row into the slice; the hinge then solves the
next round's pose from it, warm-started from the previous one. The diffusion's ``E_t`` travels between rounds
in ``LocalAssignment.refinement_state``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dmm_align.models.base import Refinement, RefinementOutput
from dmm_align.models.features import PairFeatures
from dmm_align.models.matching.fine import LocalAssignment, pair_seeds
from dmm_align.registry import AXES
from dmm_align.types import GeometricState, PairBatch

__all__ = [
    "NoiseSchedule",
    "CosineSchedule",
    "LinearSchedule",
    "GroundTruthTarget",
    "InitialTarget",
    "X0Prediction",
    "EpsPrediction",
    "GeometricCues",
    "RowDenoiser",
    "DiffusionState",
    "GeometryDiffusion",
    "initial_rows",
    "stabilize",
    "neighbourhood_support",
]

_NEG = -1e4  # log of "no mass" that stays finite through softmax and its gradient


# ----------------------------------------------------------------------------------------------------------
# noise schedules


class NoiseSchedule:
    """``abar_t`` for integer timesteps 0..T (``abar_0`` = 1).

    Args:
        steps: T.
    """

    def __init__(self, steps: int = 1000) -> None:
        if steps < 1:
            raise ValueError(f"the noise schedule needs at least one step, got {steps}")
        self.steps = int(steps)

    def alpha_bar(self, t: Tensor) -> Tensor:
        raise NotImplementedError


class CosineSchedule(NoiseSchedule):
    """Nichol & Dhariwal's cosine schedule, ``abar_t = f(t) / f(0)``, ``f(t) = cos((t/T + s) / (1 + s) pi/2)^2``.

    Example:
        >>> schedule = CosineSchedule(1000)
        >>> round(float(schedule.alpha_bar(torch.tensor(0))), 6), float(schedule.alpha_bar(torch.tensor(1000))) < 1e-3
        (1.0, True)
    """

    def __init__(self, steps: int = 1000, offset: float = 0.008) -> None:
        super().__init__(steps)
        self.offset = float(offset)

    def alpha_bar(self, t: Tensor) -> Tensor:
        def f(x: Tensor) -> Tensor:
            return torch.cos((x / self.steps + self.offset) / (1 + self.offset) * math.pi / 2).square()

        t = t.to(torch.float32)
        return (f(t) / f(torch.zeros_like(t))).clamp(1e-5, 1.0)


class LinearSchedule(NoiseSchedule):
    """DDPM's linear betas from ``beta_start`` to ``beta_end``; ``abar_t = prod_{s <= t} (1 - beta_s)``.

    Example:
        >>> float(LinearSchedule(1000).alpha_bar(torch.tensor(0)))
        1.0
    """

    def __init__(self, steps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02) -> None:
        super().__init__(steps)
        betas = torch.linspace(beta_start, beta_end, self.steps, dtype=torch.float64)
        self._table = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)]).to(torch.float32)

    def alpha_bar(self, t: Tensor) -> Tensor:
        return self._table.to(t.device)[t.long().clamp(0, self.steps)]


# ----------------------------------------------------------------------------------------------------------
# rows of the local slice


def _real_entries(assignment: LocalAssignment) -> Tensor:
    """(P, m, k + 1) bool: real candidates of real rows, and every real row's dustbin."""
    real = torch.isfinite(assignment.topk_logits) & assignment.row_mask[..., None]
    return torch.cat([real, assignment.row_mask[..., None]], dim=-1)


def initial_rows(assignment: LocalAssignment) -> Tensor:
    """(P, m, k + 1) log of each row's initial distribution over its k candidates and the dustbin.

    The slice's weights plus the dustbin mass, renormalized (a formulation without a dustbin, or mass outside
    the top k, leaves rows that do not sum to 1); padding entries get a large negative log.
    """
    weights = torch.cat([assignment.topk_weights, assignment.dustbin[..., None]], dim=-1)
    weights = torch.where(_real_entries(assignment), weights.clamp_min(1e-6), torch.zeros_like(weights))
    total = weights.sum(-1, keepdim=True).clamp_min(1e-6)
    return torch.where(weights > 0, (weights / total).log(), torch.full_like(weights, _NEG))


def stabilize(log_rows: Tensor, assignment: LocalAssignment) -> Tensor:
    """One log-space Sinkhorn step over the local submatrix with its dustbin: rows normalized over their k + 1
    entries, then each point's mass over the patch pair's rows capped at 1, the removed mass given to the
    row's dustbin. Every returned row sums to 1, every column to at most 1.

    Args:
        log_rows: (P, m, k + 1) row scores (log-unnormalized); padding entries are ignored.
        assignment: whose ``topk_index`` says which point each candidate entry is.

    Returns:
        (P, m, k + 1) log probabilities (large negative on padding).
    """
    real = _real_entries(assignment)
    log_rows = torch.where(real, log_rows, torch.full_like(log_rows, _NEG))
    rows = torch.softmax(log_rows, dim=-1) * real
    cand = rows[..., :-1]
    num_pairs, num_rows, k = cand.shape
    num_cols = assignment.points.shape[1]
    index = assignment.topk_index.reshape(num_pairs, num_rows * k)
    col_mass = cand.new_zeros(num_pairs, num_cols).scatter_add(1, index, cand.reshape(num_pairs, -1))
    scale = 1.0 / col_mass.clamp_min(1.0)
    cand = cand * scale.gather(1, index).reshape(num_pairs, num_rows, k)
    dustbin = (1.0 - cand.sum(-1, keepdim=True)).clamp_min(0.0)
    rows = torch.cat([cand, dustbin], dim=-1)
    return torch.where(real & (rows > 0), rows.clamp_min(1e-12).log(), torch.full_like(rows, _NEG))


def neighbourhood_support(assignment: LocalAssignment, radius_px: float, radius_m: float) -> Tensor:
    """(P, m, k) share of each pixel's image neighbours (other rows of its patch within ``radius_px``) whose
    current best candidate lies within ``radius_m`` of the candidate point; 0 without neighbours.

    A coherent patch (neighbouring pixels matched to neighbouring points) gives its matches support 1; an
    isolated match that its neighbours disagree with gets 0.
    """
    with torch.no_grad():
        pixels = assignment.pixels
        rows = assignment.row_mask
        near_px = torch.cdist(pixels, pixels) <= radius_px
        eye = torch.eye(pixels.shape[1], dtype=torch.bool, device=pixels.device)
        neighbours = near_px & ~eye & rows[:, :, None] & rows[:, None, :]  # (P, m, m)
        candidates = assignment.candidate_points  # (P, m, k, 3)
        best = candidates[:, :, 0]  # (P, m, 3) each row's current best candidate
        real_best = torch.isfinite(assignment.topk_logits[..., 0]) & rows
        # (P, m_i, k, m_n): distance of candidate (i, j) to neighbour n's best point
        gap = torch.cdist(candidates.flatten(1, 2), best).reshape(*candidates.shape[:3], -1)
        agree = (gap <= radius_m) & real_best[:, None, None, :]
        weight = neighbours[:, :, None, :].to(candidates.dtype)
        count = weight.sum(-1)
        support = (agree.to(candidates.dtype) * weight).sum(-1) / count.clamp_min(1.0)
    return support * torch.isfinite(assignment.topk_logits)


# ----------------------------------------------------------------------------------------------------------
# targets and parameterizations


class GroundTruthTarget:
    """x_0 = the GT local assignment: per row a one-hot over its k candidates + dustbin (the dustbin where no
    candidate is the row's GT point, or the row has none)."""

    def __call__(self, assignment: LocalAssignment, initial: Tensor) -> Tensor | None:
        """(P, m, k + 1) target probabilities, None without ground truth."""
        if assignment.gt_col is None:
            return None
        hit = (assignment.topk_index == assignment.gt_col[..., None]) & torch.isfinite(assignment.topk_logits)
        hit = hit & (hit.cumsum(-1) == 1)  # the first hit only
        dustbin = ~hit.any(-1, keepdim=True)
        return torch.cat([hit, dustbin], dim=-1).to(initial.dtype) * _real_entries(assignment)


class InitialTarget:
    """x_0 = the initial feature-based E (the paper's literal text): the denoiser learns to reproduce E from
    its noised version and the geometry; no GT is read."""

    def __call__(self, assignment: LocalAssignment, initial: Tensor) -> Tensor | None:
        return initial.detach().exp() * _real_entries(assignment)


class X0Prediction:
    """The denoiser's output is the row's logits over its k + 1 entries: x_0 = 2 p - 1 with p their stabilized
    softmax. Loss: focal-weighted NLL of p against the target, ``-sum target (1 - p)^gamma log p`` (gamma 0:
    NLL), averaged over real rows.

    Args:
        focal_gamma: the focal exponent.
    """

    def __init__(self, focal_gamma: float = 0.0) -> None:
        self.focal_gamma = float(focal_gamma)

    def log_rows(self, output: Tensor, noisy: Tensor, alpha_bar: Tensor, assignment: LocalAssignment, temperature: float) -> Tensor:
        return stabilize(output, assignment)

    def loss(self, output: Tensor, log_rows: Tensor, noise: Tensor, target: Tensor, real: Tensor, rows: Tensor) -> Tensor:
        p = log_rows.exp()
        weight = (1.0 - p).clamp_min(0.0).pow(self.focal_gamma) if self.focal_gamma else 1.0
        per_row = -(target * weight * log_rows * real).sum(-1)
        return (per_row * rows).sum() / rows.sum().clamp_min(1)


class EpsPrediction:
    """The denoiser's output is the noise: x_0 = (E_t - sqrt(1 - abar) eps_hat) / sqrt(abar), p its
    stabilized softmax at ``temperature``. Loss: MSE of eps_hat on the real entries."""

    def log_rows(self, output: Tensor, noisy: Tensor, alpha_bar: Tensor, assignment: LocalAssignment, temperature: float) -> Tensor:
        x0 = (noisy - (1 - alpha_bar).sqrt() * output) / alpha_bar.sqrt()
        return stabilize(x0.clamp(-1.0, 1.0) / temperature, assignment)

    def loss(self, output: Tensor, log_rows: Tensor, noise: Tensor, target: Tensor, real: Tensor, rows: Tensor) -> Tensor:
        return ((output - noise).square() * real).sum() / real.sum().clamp_min(1)


# ----------------------------------------------------------------------------------------------------------
# geometric conditioning


class GeometricCues(nn.Module):
    """G_t per candidate entry from the current round's geometric state, each cue switchable.

    Channels (in this order, those switched on): ``reprojection`` log(1 + residual / ``residual_scale_px``);
    ``depth_order`` tanh(front gap / ``depth_scale_m``) (> 0: behind the visible surface, occluded);
    ``visibility`` the visibility flag; ``support`` :func:`neighbourhood_support`. Plus one channel that is 1
    where the state holds a solver's pose (cues are zero where the pose failed: they describe no estimate).
    The dustbin entry gets zeros.

    Args:
        reprojection, depth_order, visibility, support: the cues switched on.
        residual_scale_px, depth_scale_m: the cues' scales.
        support_radius_px, support_radius_m: :func:`neighbourhood_support`'s radii.
    """

    def __init__(
        self,
        reprojection: bool = True,
        depth_order: bool = True,
        visibility: bool = True,
        support: bool = True,
        residual_scale_px: float = 8.0,
        depth_scale_m: float = 0.1,
        support_radius_px: float = 6.0,
        support_radius_m: float = 0.05,
    ) -> None:
        super().__init__()
        self.switches = {"reprojection": reprojection, "depth_order": depth_order, "visibility": visibility,
                         "support": support}
        self.residual_scale_px = float(residual_scale_px)
        self.depth_scale_m = float(depth_scale_m)
        self.support_radius_px = float(support_radius_px)
        self.support_radius_m = float(support_radius_m)

    @property
    def channels(self) -> int:
        return sum(self.switches.values()) + 1

    def extra_repr(self) -> str:
        return ", ".join(name for name, on in self.switches.items() if on) or "no cues"

    def forward(self, state: GeometricState | None, assignment: LocalAssignment) -> Tensor:
        """(P, m, k + 1, channels), detached (the refinement reads the pose; it does not move it)."""
        num_pairs, num_rows, k = assignment.topk_index.shape
        zeros = assignment.topk_weights.new_zeros(num_pairs, num_rows, k)
        if state is None:
            solved = zeros
        else:
            success = state.success if state.success is not None else torch.ones_like(state.transform[:, 0, 0], dtype=torch.bool)
            solved = success[assignment.pair_batch].to(zeros.dtype)[:, None, None].expand_as(zeros)
        cues = []
        if self.switches["reprojection"]:
            cues.append(zeros if state is None else torch.log1p(state.residual.detach().clamp(0, 1e4) / self.residual_scale_px))
        if self.switches["depth_order"]:
            cues.append(zeros if state is None else torch.tanh(state.front_gap.detach() / self.depth_scale_m))
        if self.switches["visibility"]:
            cues.append(zeros if state is None else state.visible.to(zeros.dtype))
        if self.switches["support"]:
            cues.append(neighbourhood_support(assignment, self.support_radius_px, self.support_radius_m))
        cues = [torch.nan_to_num(c) * solved for c in cues] + [solved]
        per_candidate = torch.stack(cues, dim=-1)  # (P, m, k, channels)
        dustbin = per_candidate.new_zeros(num_pairs, num_rows, 1, per_candidate.shape[-1])
        return torch.cat([per_candidate, dustbin], dim=2)


# ----------------------------------------------------------------------------------------------------------
# the denoiser


def timestep_embedding(t: Tensor, dim: int, steps: int) -> Tensor:
    """(R,) integer timesteps -> (R, dim) sinusoidal features of t / T."""
    half = dim // 2
    frequencies = torch.exp(-math.log(1000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    angles = (t.to(torch.float32) / steps * 1000.0)[:, None] * frequencies[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class RowDenoiser(nn.Module):
    """f_theta over each row's k + 1 entries: a per-entry embedding of [E_t, the stabilized projection of E_t,
    the initial log assignment, the dustbin flag, G_t], plus a time embedding, then self-attention across the
    row's entries, then one output per entry (logits for x_0-prediction, noise for eps-prediction).

    Args:
        cue_channels: G_t's channels.
        hidden_dim: the entries' width.
        num_layers, num_heads: the transformer over a row's entries.
    """

    def __init__(self, cue_channels: int, hidden_dim: int = 32, num_layers: int = 2, num_heads: int = 2) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.embed = nn.Sequential(nn.Linear(4 + cue_channels, hidden_dim), nn.ReLU(inplace=True),
                                   nn.Linear(hidden_dim, hidden_dim))
        self.time = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
        layer = nn.TransformerEncoderLayer(hidden_dim, num_heads, dim_feedforward=2 * hidden_dim, dropout=0.0,
                                           batch_first=True, norm_first=True)
        self.mixer = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.out = nn.Linear(hidden_dim, 1)

    def forward(self, noisy: Tensor, projected: Tensor, initial: Tensor, cues: Tensor, t: Tensor, real: Tensor, steps: int) -> Tensor:
        """All (P, m, k + 1[, C]); ``t`` (P, m) integer timesteps; returns (P, m, k + 1)."""
        shape = noisy.shape
        dustbin = torch.zeros_like(noisy)
        dustbin[..., -1] = 1.0
        entries = torch.stack([noisy, projected, initial.clamp_min(-20.0) / 10.0, dustbin], dim=-1)
        tokens = self.embed(torch.cat([entries, cues], dim=-1))  # (P, m, k + 1, D)
        tokens = tokens + self.time(timestep_embedding(t.reshape(-1), self.hidden_dim, steps)).reshape(*shape[:2], 1, -1)
        flat = tokens.reshape(-1, shape[-1], self.hidden_dim)
        mask = ~real.reshape(-1, shape[-1])
        mask = mask & ~mask.all(-1, keepdim=True)  # a padded row attends to itself (no all-masked softmax)
        mixed = self.mixer(flat, src_key_padding_mask=mask)
        return self.out(mixed).reshape(shape)


# ----------------------------------------------------------------------------------------------------------
# the refinement


@dataclass(frozen=True)
class DiffusionState:
    """What the diffusion carries from one loop round to the next (in ``LocalAssignment.refinement_state``).

    Attributes:
        noisy: (P, m, k + 1) E_t at the next round's timestep.
        initial: (P, m, k + 1) the initial log assignment (round 1's input).
        step: the number of DDIM steps taken.
    """

    noisy: Tensor
    initial: Tensor
    step: int


@AXES["refinement"].register("geometry_diffusion")
class GeometryDiffusion(Refinement):
    """The geometry-aware matching-matrix diffusion (module docstring).

    Args:
        schedule: the noise schedule.
        target: x_0 during training (:class:`GroundTruthTarget`, :class:`InitialTarget`).
        parameterization: :class:`X0Prediction` or :class:`EpsPrediction`.
        cues: the geometric conditioning.
        denoiser_dim, denoiser_layers, denoiser_heads: :class:`RowDenoiser`'s size.
        num_steps: DDIM steps at inference, one per loop round (the config sets it to ``loop.iterations``);
            rounds beyond it leave the slice as the last step left it.
        start_step: the timestep inference starts from (SDEdit: the initial E noised to it).
        from_noise: start from pure noise at T instead (Diff-Reg's choice; ``start_step`` is then unused).
        temperature: the softmax temperature that turns an x_0 in [-1, 1] into a row distribution.
        seed: the inference noise's seed (mixed with each pair's id: the same pair gets the same noise).
    """

    def __init__(
        self,
        schedule: NoiseSchedule,
        target: GroundTruthTarget | InitialTarget,
        parameterization: X0Prediction | EpsPrediction,
        cues: GeometricCues,
        denoiser_dim: int = 32,
        denoiser_layers: int = 2,
        denoiser_heads: int = 2,
        num_steps: int = 0,
        start_step: int = 300,
        from_noise: bool = False,
        temperature: float = 0.5,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if not 0 < start_step <= schedule.steps:
            raise ValueError(f"start_step must be in 1..{schedule.steps}, got {start_step}")
        self.schedule = schedule
        self.target = target
        self.parameterization = parameterization
        self.cues = cues
        self.denoiser = RowDenoiser(cues.channels, denoiser_dim, denoiser_layers, denoiser_heads)
        self.num_steps = int(num_steps)
        self.start_step = int(start_step)
        self.from_noise = bool(from_noise)
        self.temperature = float(temperature)
        self.seed = int(seed)

    def extra_repr(self) -> str:
        start = "noise" if self.from_noise else f"initial E at t={self.start_step}"
        return (f"T={self.schedule.steps}, target={type(self.target).__name__}, "
                f"parameterization={type(self.parameterization).__name__}, start={start}")

    def forward(self, assignment: LocalAssignment, state: GeometricState, batch: PairBatch, feats: PairFeatures) -> RefinementOutput:
        previous = assignment.refinement_state if isinstance(assignment.refinement_state, DiffusionState) else None
        initial = previous.initial if previous is not None else initial_rows(assignment).detach()
        cues = self.cues(state, assignment)
        if self.training:
            return self._train_round(assignment, initial, cues, previous)
        return self._inference_round(assignment, initial, cues, batch, previous)

    # --- training ---------------------------------------------------------------------------------------

    def _train_round(self, assignment: LocalAssignment, initial: Tensor, cues: Tensor,
                     previous: DiffusionState | None) -> RefinementOutput:
        target = self.target(assignment, initial)
        real = _real_entries(assignment).to(initial.dtype)
        rows = assignment.row_mask.to(initial.dtype)
        x0 = (2.0 * (initial.exp() if target is None else target) - 1.0) * real
        t = torch.randint(1, self.schedule.steps + 1, assignment.row_mask.shape, device=x0.device)
        alpha_bar = self.schedule.alpha_bar(t).to(x0.dtype)[..., None]
        noise = torch.randn_like(x0) * real
        noisy = alpha_bar.sqrt() * x0 + (1 - alpha_bar).sqrt() * noise
        output, log_rows = self._denoise(noisy, alpha_bar, t, initial, cues, assignment)
        losses = {}
        if target is not None:
            losses["diff"] = self.parameterization.loss(output, log_rows, noise, target, real, rows)
        # each training round draws its own timesteps; the state carries the initial E to the next round
        state = DiffusionState(noisy.detach(), initial, 1 if previous is None else previous.step + 1)
        return RefinementOutput(self._written(assignment, log_rows, state), losses)

    # --- inference ---------------------------------------------------------------------------------------

    def _timesteps(self, rounds: int) -> list[int]:
        """The DDIM timesteps from the start down to 0 (``rounds + 1`` values)."""
        start = self.schedule.steps if self.from_noise else self.start_step
        return [round(start * (rounds - i) / rounds) for i in range(rounds + 1)]

    def _inference_round(self, assignment: LocalAssignment, initial: Tensor, cues: Tensor, batch: PairBatch,
                         previous: DiffusionState | None) -> RefinementOutput:
        rounds = max(self.num_steps, 1)
        step = 0 if previous is None else previous.step
        if step >= rounds:  # more loop rounds than steps: the slice stays as the last step left it
            return RefinementOutput(assignment)
        timesteps = self._timesteps(rounds)
        t_now, t_next = timesteps[step], timesteps[step + 1]
        real = _real_entries(assignment).to(initial.dtype)
        noisy = previous.noisy if previous is not None else self._start(initial, real, assignment, batch, t_now)
        t = torch.full(assignment.row_mask.shape, t_now, dtype=torch.long, device=noisy.device)
        alpha_now = self.schedule.alpha_bar(t).to(noisy.dtype)[..., None]
        _, log_rows = self._denoise(noisy, alpha_now, t, initial, cues, assignment)
        x0 = (2.0 * log_rows.exp() - 1.0) * real
        eps = (noisy - alpha_now.sqrt() * x0) / (1 - alpha_now).sqrt().clamp_min(1e-4)
        alpha_next = self.schedule.alpha_bar(torch.full_like(t, t_next)).to(noisy.dtype)[..., None]
        noisy_next = (alpha_next.sqrt() * x0 + (1 - alpha_next).sqrt() * eps) * real
        state = DiffusionState(noisy_next, initial, step + 1)
        return RefinementOutput(self._written(assignment, log_rows, state))

    def _start(self, initial: Tensor, real: Tensor, assignment: LocalAssignment, batch: PairBatch, t: int) -> Tensor:
        """E at the first timestep: the initial E noised to it, or pure noise; the noise is drawn per pair id."""
        # per patch pair: its image's id mixed with the patch pair itself, so patch pairs get different noise
        pairs = assignment.patch_pairs
        seeds = pair_seeds(batch, assignment.pair_batch) + 1000003 * pairs.img_patch_index + 7919 * pairs.pcd_node_index
        noise = torch.stack([
            torch.randn(initial.shape[1:], generator=torch.Generator().manual_seed(int(s) + self.seed), dtype=initial.dtype)
            for s in seeds.tolist()
        ]).to(initial.device) if seeds.numel() else torch.zeros_like(initial)
        if self.from_noise:
            return noise * real
        alpha = self.schedule.alpha_bar(torch.tensor(t)).to(initial.dtype)
        x0 = 2.0 * initial.exp() - 1.0
        return (alpha.sqrt() * x0 + (1 - alpha).sqrt() * noise) * real

    # --- shared ------------------------------------------------------------------------------------------

    def _denoise(self, noisy: Tensor, alpha_bar: Tensor, t: Tensor, initial: Tensor, cues: Tensor,
                 assignment: LocalAssignment) -> tuple[Tensor, Tensor]:
        """The denoiser's output and the row distribution it implies (log, stabilized)."""
        real = _real_entries(assignment)
        projected = stabilize(noisy / self.temperature, assignment).exp()
        output = self.denoiser(noisy, projected, initial, cues, t, real, self.schedule.steps)
        return output, self.parameterization.log_rows(output, noisy, alpha_bar, assignment, self.temperature)

    @staticmethod
    def _written(assignment: LocalAssignment, log_rows: Tensor, state: DiffusionState | None) -> LocalAssignment:
        """The assignment with the refined rows written into its top-k slice, re-sorted best first (the
        extraction reads the first candidate as the row's best); the slice's scores become the refined log
        weights, so a cap that ranks by score ranks by the refinement's confidence."""
        real = torch.isfinite(assignment.topk_logits)
        log_cand = torch.where(real, log_rows[..., :-1], torch.full_like(log_rows[..., :-1], float("-inf")))
        order = torch.argsort(log_cand.detach(), dim=-1, descending=True, stable=True)
        log_cand = log_cand.gather(-1, order)
        if state is not None:  # the carried rows follow the slice's new order (the dustbin stays last)
            full = torch.cat([order, torch.full_like(order[..., :1], order.shape[-1])], dim=-1)
            state = DiffusionState(state.noisy.gather(-1, full), state.initial.gather(-1, full), state.step)
        return dataclasses.replace(
            assignment,
            topk_index=assignment.topk_index.gather(-1, order),
            topk_logits=log_cand,
            topk_log_weights=log_cand,
            topk_weights=torch.where(torch.isfinite(log_cand), log_cand.exp(), torch.zeros_like(log_cand)),
            log_dustbin=torch.where(assignment.row_mask, log_rows[..., -1], torch.full_like(log_rows[..., -1], float("-inf"))),
            refinement_state=state,
        )
