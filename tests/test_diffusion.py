"""The geometry-aware matching-matrix diffusion (dmm_align/models/diffusion.py), the loop's ``refine`` stage:
the row / column stabilization, the denoiser's shapes and gradients under both parameterizations and both
training targets, the geometric cues on hand-made scenes, that the GT pose reaches nothing but the training
target, the inference chain over the loop's rounds, and the identities (no loop round, no refinement, the
GT target's one-hot rows).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor

from dmm_align.config import compose
from dmm_align.geometry import backproject
from dmm_align.models.diffusion import (
    DiffusionState,
    EpsPrediction,
    GeometricCues,
    GeometryDiffusion,
    GroundTruthTarget,
    InitialTarget,
    X0Prediction,
    initial_rows,
    neighbourhood_support,
    stabilize,
)
from dmm_align.models.identity import NoRefinement
from dmm_align.models.loop import ZBufferGeometry
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.registry import AXES
from dmm_align.tasks import build_model
from dmm_align.types import PairBatch, PoseEstimate
from stage_inputs import TINY_SCALE, two_plane_batch

# untrained tiny weights: keep every row's best entry (dustbin or not), a cheap RANSAC init for the hinge
BASE = [*TINY_SCALE, "model.extraction.threshold=-1", "model.extraction.reject_dustbin_rows=false",
        "model.coarse.fallback_pairs=24", "protocol.ransac_iterations=300", "model.hinge.init_iterations=300",
        "logger=none", "paths.run_dir=/tmp/unused"]
EPS_TARGET = "model.refinement.parameterization._target_=dmm_align.models.diffusion.EpsPrediction"
EPS = (EPS_TARGET,)
INITIAL = "model.refinement.target._target_=dmm_align.models.diffusion.InitialTarget"


# ----------------------------------------------------------------------------------------------------------
# helpers


def _model(*overrides: str, preset: str = "geometry_diffusion"):
    """A tiny ``preset`` built from the real config."""
    torch.manual_seed(0)
    return build_model(compose("train", [f"model={preset}", *BASE, *overrides]))


def _gt_pose(batch: PairBatch) -> PoseEstimate:
    return PoseEstimate(batch.cloud_to_image, torch.ones(batch.batch_size, dtype=torch.bool), "gt")


@dataclass(frozen=True)
class Stages:
    batch: PairBatch
    feats: object
    assignment: LocalAssignment
    state: object


def _stages(model, train: bool) -> Stages:
    """encode -> coarse -> fine on the two-plane batch, and the GT pose's geometric state (no grad)."""
    batch = two_plane_batch()
    model.train(train)
    torch.manual_seed(0)
    with torch.no_grad():
        feats = model.encode(batch)
        assignment = model.fine(batch, feats, model.coarse(batch, feats))
        state = model.geometry(_gt_pose(batch), batch, assignment)
    return Stages(batch, feats, assignment, state)


@pytest.fixture(scope="module")
def base_model():
    return _model()


@pytest.fixture(scope="module")
def train_stages(base_model) -> Stages:
    return _stages(base_model, train=True)


@pytest.fixture(scope="module")
def eval_stages(base_model) -> Stages:
    return _stages(base_model, train=False)


@dataclass(frozen=True)
class _Slice:
    """A hand-made stand-in for :class:`LocalAssignment`: the fields the diffusion's helpers, the cues and the
    z-buffer geometry read."""

    topk_index: Tensor
    topk_logits: Tensor
    topk_weights: Tensor
    log_dustbin: Tensor
    points: Tensor
    pixels: Tensor
    pair_batch: Tensor
    row_mask: Tensor
    gt_col: Tensor | None = None
    refinement_state: object | None = None

    @property
    def dustbin(self) -> Tensor:
        return self.log_dustbin.exp()

    @property
    def candidate_points(self) -> Tensor:
        num_pairs, num_rows, k = self.topk_index.shape
        flat = self.topk_index.reshape(num_pairs, num_rows * k)
        return self.points.gather(1, flat[..., None].expand(-1, -1, 3)).reshape(num_pairs, num_rows, k, 3)


def _slice(topk_index: Tensor, num_cols: int, *, row_mask: Tensor | None = None, real: Tensor | None = None,
           points: Tensor | None = None, pixels: Tensor | None = None) -> _Slice:
    num_pairs, num_rows, k = topk_index.shape
    row_mask = torch.ones(num_pairs, num_rows, dtype=torch.bool) if row_mask is None else row_mask
    real = torch.ones_like(topk_index, dtype=torch.bool) if real is None else real
    logits = torch.where(real, torch.zeros(topk_index.shape), torch.full(topk_index.shape, float("-inf")))
    return _Slice(
        topk_index, logits, real.float() / (k + 1), torch.full((num_pairs, num_rows), -1.0),
        torch.zeros(num_pairs, num_cols, 3) if points is None else points,
        torch.zeros(num_pairs, num_rows, 2) if pixels is None else pixels,
        torch.zeros(num_pairs, dtype=torch.long), row_mask,
    )


def _column_mass(probs: Tensor, assignment) -> Tensor:
    """(P, n) each column's mass over its patch pair's rows (the candidate entries scattered by topk_index)."""
    num_pairs, num_rows, k = assignment.topk_index.shape
    cand = probs[..., :-1].reshape(num_pairs, num_rows * k)
    return cand.new_zeros(num_pairs, assignment.points.shape[1]).scatter_add(
        1, assignment.topk_index.reshape(num_pairs, -1), cand)


def _refine(refinement, stages: Stages, *, batch: PairBatch | None = None, assignment=None, seed: int = 0):
    torch.manual_seed(seed)
    return refinement(stages.assignment if assignment is None else assignment, stages.state,
                      stages.batch if batch is None else batch, stages.feats)


def _assert_same_slice(a: LocalAssignment, b: LocalAssignment) -> None:
    assert torch.equal(a.topk_index, b.topk_index)
    for name in ("topk_logits", "topk_weights", "log_dustbin"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.refinement_state.noisy, b.refinement_state.noisy)


def _assert_valid_slice(assignment: LocalAssignment) -> None:
    """Sorted best first, and every real row's candidates + dustbin sum to 1."""
    real = torch.isfinite(assignment.topk_logits)
    both = real[..., 1:] & real[..., :-1]
    step = assignment.topk_weights[..., 1:] - assignment.topk_weights[..., :-1]
    assert (step[both] <= 1e-7).all()
    total = assignment.topk_weights.sum(-1) + assignment.dustbin
    rows = assignment.row_mask
    torch.testing.assert_close(total[rows], torch.ones_like(total[rows]), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------------------
# 1. stabilize


def test_stabilize_rows_sum_to_one_and_columns_are_capped(eval_stages: Stages) -> None:
    """On the real slice with padding added (two padded rows, some padded candidates) and peaked random
    scores: real rows sum to 1, each point's mass over its patch pair's rows is <= 1, padding holds no mass."""
    a = eval_stages.assignment
    row_mask = a.row_mask.clone()
    row_mask[0, :2] = False
    real = torch.isfinite(a.topk_logits).clone()
    real[1, :, -1] = False
    padded = _slice(a.topk_index, a.points.shape[1], row_mask=row_mask, real=real)
    generator = torch.Generator().manual_seed(0)
    log_rows = 4.0 * torch.randn(*a.topk_index.shape[:2], a.num_candidates + 1, generator=generator)
    probs = stabilize(log_rows, padded).exp()

    rows = probs.sum(-1)
    torch.testing.assert_close(rows[row_mask], torch.ones_like(rows[row_mask]), atol=1e-5, rtol=0)
    assert (_column_mass(probs, padded) <= 1 + 1e-5).all()
    assert (_column_mass(torch.softmax(log_rows, -1), padded) > 1.5).any()  # the cap did something
    entries = torch.cat([real & row_mask[..., None], row_mask[..., None]], dim=-1)
    assert (probs[~entries] < 1e-6).all()


def test_stabilize_gives_a_shared_points_excess_to_the_dustbins() -> None:
    """Rows 0 and 1 put all their mass on point 0, row 2 on point 1: point 0's column is capped at 1 (each
    row keeps half), the other half goes to each row's dustbin; row 2 is untouched."""
    index = torch.tensor([[[0, 2], [0, 3], [1, 4]]])
    assignment = _slice(index, 5)
    log_rows = torch.tensor([[[20.0, -20.0, -20.0], [20.0, -20.0, -20.0], [20.0, -20.0, -20.0]]])
    probs = stabilize(log_rows, assignment).exp()
    assert _column_mass(probs, assignment)[0, 0].item() == pytest.approx(1.0, abs=1e-5)
    torch.testing.assert_close(probs[0, :2, 0], torch.full((2,), 0.5), atol=1e-5, rtol=0)
    torch.testing.assert_close(probs[0, :2, -1], torch.full((2,), 0.5), atol=1e-5, rtol=0)
    torch.testing.assert_close(probs[0, 2], torch.tensor([1.0, 0.0, 0.0]), atol=1e-5, rtol=0)
    # rows whose columns are all under the cap only get normalized
    free = torch.tensor([[[1.0, 0.5, -1.0], [0.0, 2.0, 0.3], [-0.5, 0.1, 0.2]]])
    torch.testing.assert_close(stabilize(free, assignment), torch.log_softmax(free, -1), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------------------
# 2. the denoiser: shapes and gradients


@pytest.mark.parametrize("target", ["gt", "initial"])
@pytest.mark.parametrize("parameterization", ["x0", "eps"])
def test_training_round_shapes_loss_and_gradient(train_stages: Stages, parameterization: str, target: str) -> None:
    overrides = [*EPS] * (parameterization == "eps") + [INITIAL] * (target == "initial")
    model = _model(*overrides)
    refinement = model.refinement
    assert type(refinement) is GeometryDiffusion and AXES["refinement"].get("geometry_diffusion") is GeometryDiffusion
    assert type(refinement.parameterization) is (EpsPrediction if parameterization == "eps" else X0Prediction)
    assert type(refinement.target) is (InitialTarget if target == "initial" else GroundTruthTarget)
    assert model.loop.iterations == 1 and "diff" in model.loss_weights

    refinement.train()
    a = train_stages.assignment
    out = _refine(refinement, train_stages)
    refined = out.assignment
    for name in ("topk_index", "topk_logits", "topk_log_weights", "topk_weights"):
        assert getattr(refined, name).shape == getattr(a, name).shape, name
    assert refined.log_dustbin.shape == a.log_dustbin.shape
    # the slice is re-sorted, not re-drawn: each row keeps its candidates
    assert torch.equal(refined.topk_index.sort(-1).values, a.topk_index.sort(-1).values)
    assert isinstance(refined.refinement_state, DiffusionState) and refined.refinement_state.step == 1
    _assert_valid_slice(refined)

    diff = out.losses["diff"]
    assert diff.ndim == 0 and torch.isfinite(diff)
    refinement.zero_grad()
    diff.backward()
    grads = {name: p.grad for name, p in refinement.denoiser.named_parameters()}
    assert all(g is not None for g in grads.values())
    assert sum(float(g.abs().sum()) for g in grads.values()) > 0
    assert float(refinement.denoiser.out.weight.grad.abs().sum()) > 0


def test_switching_the_parameterization_target_alone_builds() -> None:
    assert type(_model(EPS_TARGET).refinement.parameterization) is EpsPrediction


def test_training_step_adds_the_diff_term(base_model) -> None:
    """The preset's training step: round 1 refines under round 0's hinge pose and its L_diff enters the loss."""
    batch = two_plane_batch()
    base_model.train()
    torch.manual_seed(0)
    out = base_model.model_step(batch, "train")
    assert len(out.rounds) == 2 and out.rounds[1].losses.keys() == {"diff"}
    assert torch.isfinite(out.loss_terms["diff"]) and out.loss.requires_grad
    assert isinstance(out.assignment.refinement_state, DiffusionState)


# ----------------------------------------------------------------------------------------------------------
# 3. the cues on hand-made scenes

FOCAL, CX, CY, HEIGHT, WIDTH = 100.0, 32.0, 24.0, 48, 64
ROW_PIXELS = torch.tensor([[20.0, 20.0], [21.0, 20.0], [20.0, 21.0], [21.0, 21.0]])
FAR_PIXEL = torch.tensor([[35.0, 35.0]])


def _hand_scene() -> tuple[PairBatch, _Slice]:
    """A dense fronto-parallel plane at z = 2 m (one cloud point per pixel of [8, 40)^2, identity pose) and two
    patch pairs of the same four neighbouring pixels. Each row's candidates: [its pixel's surface point, the
    same ray at z = 3 m (behind the surface), the surface point of pixel (35, 35) (far)]. Patch 0 ranks them
    in that order (coherent); patch 1 ranks row 3's far point first (its neighbours' best points are far)."""
    intrinsics = torch.tensor([[FOCAL, 0, CX], [0, FOCAL, CY], [0, 0, 1]])
    ys, xs = torch.meshgrid(torch.arange(8.0, 40.0), torch.arange(8.0, 40.0), indexing="ij")
    grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)
    cloud = backproject(grid, torch.full((grid.shape[0],), 2.0), intrinsics)
    batch = PairBatch(
        image=torch.zeros(1, 1, HEIGHT, WIDTH), depth=torch.full((1, HEIGHT, WIDTH), 2.0),
        intrinsics=intrinsics[None], image_scale=torch.ones(1, 2), points=cloud,
        lengths=torch.tensor([cloud.shape[0]]), cloud_to_image=torch.eye(4)[None], scene=["hand"],
        pair_id=["hand/0"], overlap=torch.ones(1),
    )
    surface = backproject(ROW_PIXELS, torch.full((4,), 2.0), intrinsics)
    behind = backproject(ROW_PIXELS, torch.full((4,), 3.0), intrinsics)
    far = backproject(FAR_PIXEL, torch.full((1,), 2.0), intrinsics).expand(4, 3)
    points = torch.stack([surface, behind, far], dim=1).reshape(12, 3)  # column 3 i + j
    index = (3 * torch.arange(4))[:, None] + torch.arange(3)[None]
    incoherent = index.clone()
    incoherent[3] = torch.tensor([11, 9, 10])
    topk_index = torch.stack([index, incoherent])
    return batch, _slice(topk_index, 12, points=points.expand(2, 12, 3).clone(),
                         pixels=ROW_PIXELS.expand(2, 4, 2).clone())


CUES = dict(residual_scale_px=8.0, depth_scale_m=0.1, support_radius_px=6.0, support_radius_m=0.05)


def test_cues_on_a_hand_made_scene() -> None:
    """Under the true pose: the pixel's own surface point has reprojection ~0, depth order ~0, is visible and
    supported (patch 0 is coherent); the point behind the surface on the same ray has depth order > 0 and is
    not visible; the far point has a large reprojection and no support; the dustbin's cues are zeros."""
    batch, rows = _hand_scene()
    state = ZBufferGeometry(0.05)(_gt_pose(batch), batch, rows)
    cues = GeometricCues(**CUES)(state, rows)
    assert cues.shape == (2, 4, 4, 5)
    reprojection, depth_order, visibility, support, solved = cues[0].unbind(-1)
    # own surface point
    assert (reprojection[:, 0].abs() < 1e-3).all() and (depth_order[:, 0].abs() < 1e-3).all()
    assert (visibility[:, 0] == 1).all() and (support[:, 0] == 1).all()
    # behind the surface the pixel sees (same ray: no reprojection residual)
    assert (depth_order[:, 1] > 0.99).all() and (visibility[:, 1] == 0).all()
    assert (reprojection[:, 1].abs() < 1e-3).all() and (support[:, 1] == 0).all()
    # far point: on the surface at its own projection, far from the pixel
    assert (reprojection[:, 2] > 1.0).all() and (visibility[:, 2] == 1).all() and (support[:, 2] == 0).all()
    assert (solved[:, :3] == 1).all()
    assert (cues[:, :, -1] == 0).all()  # dustbin entries
    # the closed forms
    torch.testing.assert_close(reprojection[:, :3], torch.log1p(state.residual[0] / 8.0))
    torch.testing.assert_close(depth_order[:, :3], torch.tanh(state.front_gap[0] / 0.1))


def test_neighbourhood_support_is_one_when_coherent_and_zero_when_the_neighbours_disagree() -> None:
    _, rows = _hand_scene()
    support = neighbourhood_support(rows, radius_px=6.0, radius_m=0.05)
    assert (support[0, :, 0] == 1).all()  # coherent patch: every neighbour's best point is next to it
    assert support[1, 3, 0] == 0  # row 3's best (the far point): none of its neighbours agrees
    torch.testing.assert_close(support[1, :3, 0], torch.full((3,), 2 / 3))  # 2 of their 3 neighbours agree
    # no neighbour within the pixel radius: support 0
    assert (neighbourhood_support(rows, radius_px=0.5, radius_m=0.05) == 0).all()


def test_a_failed_pose_or_no_state_gives_zero_cues() -> None:
    batch, rows = _hand_scene()
    state = ZBufferGeometry(0.05)(_gt_pose(batch), batch, rows)
    cues = GeometricCues(**CUES)
    assert cues(state, rows).abs().sum() > 0
    failed = dataclasses.replace(state, success=torch.tensor([False]))
    assert (cues(failed, rows) == 0).all()
    assert (cues(None, rows) == 0).all()


@pytest.mark.parametrize("cue", ["reprojection", "depth_order", "visibility", "support"])
def test_switching_a_cue_off_removes_its_channel(cue: str) -> None:
    batch, rows = _hand_scene()
    state = ZBufferGeometry(0.05)(_gt_pose(batch), batch, rows)
    names = ["reprojection", "depth_order", "visibility", "support"]
    full = GeometricCues(**CUES)
    reduced = GeometricCues(**CUES, **{cue: False})
    assert full.channels == 5 and reduced.channels == 4
    kept = [i for i, name in enumerate(names) if name != cue] + [4]
    torch.testing.assert_close(reduced(state, rows), full(state, rows)[..., kept])
    assert GeometricCues(False, False, False, False).channels == 1
    # from the config: the denoiser's per-entry input is [E_t, projection, initial, dustbin flag] + the cues
    model = _model(f"model.refinement.cues.{cue}=false")
    assert model.refinement.cues.channels == 4 and model.refinement.denoiser.embed[0].in_features == 8


# ----------------------------------------------------------------------------------------------------------
# 4. the GT pose reaches nothing but the training target


def test_inference_round_reads_no_ground_truth(base_model, eval_stages: Stages) -> None:
    refinement = base_model.refinement.eval()
    batch = eval_stages.batch
    generator = torch.Generator().manual_seed(3)
    garbage = dataclasses.replace(batch, cloud_to_image=torch.randn(2, 4, 4, generator=generator),
                                  depth=torch.rand(batch.depth.shape, generator=generator))
    no_gt_col = dataclasses.replace(eval_stages.assignment, gt_col=torch.zeros_like(eval_stages.assignment.gt_col))
    with torch.no_grad():
        reference = _refine(refinement, eval_stages).assignment
        _assert_same_slice(reference, _refine(refinement, eval_stages, batch=garbage, seed=1).assignment)
        _assert_same_slice(reference, _refine(refinement, eval_stages, batch=batch.without_ground_truth(), seed=2).assignment)
        _assert_same_slice(reference, _refine(refinement, eval_stages, assignment=no_gt_col, seed=3).assignment)


def test_training_round_reads_gt_col_only_for_the_target(train_stages: Stages) -> None:
    """With InitialTarget, neither gt_col nor the batch's GT changes the training round (same seeds); with
    GroundTruthTarget the target (and so the loss) does."""
    a = train_stages.assignment
    other = dataclasses.replace(a, gt_col=torch.randint(0, a.points.shape[1], a.gt_col.shape,
                                                        generator=torch.Generator().manual_seed(1)))
    garbage = dataclasses.replace(train_stages.batch, cloud_to_image=torch.randn(2, 4, 4))
    refinement = _model(INITIAL).refinement.train()
    with torch.no_grad():
        reference = _refine(refinement, train_stages)
        for kwargs in ({"assignment": other}, {"assignment": dataclasses.replace(a, gt_col=None)}, {"batch": garbage}):
            out = _refine(refinement, train_stages, **kwargs)
            _assert_same_slice(reference.assignment, out.assignment)
            assert torch.equal(out.losses["diff"], reference.losses["diff"])
        gt_refinement = _model().refinement.train()
        gt_loss = _refine(gt_refinement, train_stages).losses["diff"]
        assert not torch.equal(gt_loss, _refine(gt_refinement, train_stages, assignment=other).losses["diff"])
        assert _refine(gt_refinement, train_stages, assignment=dataclasses.replace(a, gt_col=None)).losses == {}


# ----------------------------------------------------------------------------------------------------------
# 5. the inference chain


def _test_step(model, batch: PairBatch | None = None):
    model.eval()
    with torch.no_grad():
        return model.model_step(two_plane_batch() if batch is None else batch, "test")


def _steps(out) -> list:
    return [None if r.assignment.refinement_state is None else r.assignment.refinement_state.step for r in out.rounds]


def test_two_loop_rounds_are_deterministic_sorted_and_normalized() -> None:
    """loop.iterations=2, num_steps=0: two refinement rounds run in the step; the outputs repeat exactly across
    calls; every refined slice is sorted best first and sums to 1 with its dustbin per real row."""
    model = _model("model.loop.iterations=2", "model.refinement.num_steps=0")
    first, second = _test_step(model), _test_step(model)
    assert len(first.rounds) == 3 and _steps(first)[:2] == [None, 1]
    assert first.rounds[0].assignment.refinement_state is None
    for a, b in zip(first.rounds[1:], second.rounds[1:]):
        _assert_same_slice(a.assignment, b.assignment)
        _assert_valid_slice(a.assignment)
    torch.testing.assert_close(first.pose.transform, second.pose.transform, rtol=0, atol=0)


def test_the_steps_follow_the_loop_rounds() -> None:
    """By default the DDIM step count is the loop's round count: one step per round, each a new slice."""
    model = _model("model.loop.iterations=2")
    assert model.refinement.num_steps == 2
    out = _test_step(model)
    assert _steps(out) == [None, 1, 2]
    assert out.rounds[2].assignment is not out.rounds[1].assignment


def test_an_explicit_two_step_chain_runs_start_to_zero() -> None:
    """num_steps=2 over loop.iterations=2: round 1 steps start_step -> start_step / 2 (state step 1), round 2
    half -> 0 (step 2); the initial E noise is drawn per pair id (same ids, same noise)."""
    model = _model("model.loop.iterations=2", "model.refinement.num_steps=2")
    refinement = model.refinement
    assert refinement._timesteps(2) == [300, 150, 0] and refinement._timesteps(1) == [300, 0]
    assert _model("model.refinement.from_noise=true").refinement._timesteps(2) == [1000, 500, 0]
    first, second = _test_step(model), _test_step(model)
    assert _steps(first) == [None, 1, 2]
    assert first.rounds[2].assignment is not first.rounds[1].assignment
    for a, b in zip(first.rounds[1:], second.rounds[1:]):
        _assert_same_slice(a.assignment, b.assignment)
        _assert_valid_slice(a.assignment)
    # the start noise follows the pair ids, not the global seed nor the call
    stages = _stages(model, train=False)
    with torch.no_grad():
        reference = _refine(refinement, stages, seed=0).assignment.refinement_state.noisy
        assert torch.equal(reference, _refine(refinement, stages, seed=5).assignment.refinement_state.noisy)
        renamed = dataclasses.replace(stages.batch, pair_id=["other/0", "other/1"])
        assert not torch.equal(reference, _refine(refinement, stages, batch=renamed).assignment.refinement_state.noisy)


def test_the_state_stays_aligned_with_the_resorted_slice(base_model, eval_stages: Stages) -> None:
    refinement = base_model.refinement.eval()
    a0 = eval_stages.assignment
    with torch.no_grad():
        a1 = _refine(refinement, eval_stages).assignment
    # the entry of a0 that holds each of a1's candidates
    position = (a1.topk_index[..., :, None] == a0.topk_index[..., None, :]).float().argmax(-1)
    assert not torch.equal(position, torch.arange(a0.num_candidates).expand_as(position))  # the sort moved some
    want = initial_rows(a0)[..., :-1].gather(-1, position)
    torch.testing.assert_close(a1.refinement_state.initial[..., :-1], want)


# ----------------------------------------------------------------------------------------------------------
# 6. identities


def test_no_loop_round_never_refines(monkeypatch) -> None:
    model = _model("model.loop.iterations=0")

    def boom(*args, **kwargs):
        raise AssertionError("the refinement ran with loop.iterations=0")

    monkeypatch.setattr(model.refinement, "forward", boom)
    out = _test_step(model)
    assert len(out.rounds) == 1 and out.assignment is out.rounds[0].assignment
    assert out.assignment.refinement_state is None
    model.train()
    torch.manual_seed(0)
    assert "diff" not in model.model_step(two_plane_batch(), "train").loss_terms


def test_no_refinement_leaves_the_slice_unchanged() -> None:
    model = _model("model/refinement=none")
    assert type(model.refinement) is NoRefinement and model.loop.iterations == 1
    out = _test_step(model)
    assert len(out.rounds) == 2 and out.rounds[1].assignment is out.rounds[0].assignment
    assert out.assignment.refinement_state is None


def test_ground_truth_target_is_one_hot_per_real_row(train_stages: Stages) -> None:
    """Per real row: 1 at the candidate that is the row's GT point, else at the dustbin; 0 on padded rows."""
    a = train_stages.assignment
    n = a.points.shape[1]
    gt_col = a.gt_col.clone()
    gt_col[:, 0::4] = a.topk_index[:, 0::4, 1]  # the second candidate
    gt_col[:, 1::4] = n  # no GT point
    row_mask = a.plan.row_mask.clone()
    row_mask[0, -3:] = False
    assignment = _slice(a.topk_index, n, row_mask=row_mask)
    assignment = dataclasses.replace(assignment, gt_col=gt_col)
    initial = initial_rows(assignment)
    target = GroundTruthTarget()(assignment, initial)
    assert target.shape == initial.shape and set(target.unique().tolist()) <= {0.0, 1.0}
    sums = target.sum(-1)
    assert (sums[row_mask] == 1).all() and (sums[~row_mask] == 0).all()
    hit = (a.topk_index == gt_col[..., None]).any(-1)
    assert (target[..., -1].bool() == (~hit & row_mask)).all()
    assert (target[:, 0::4, 1][row_mask[:, 0::4]] == 1).all()
    assert (target[:, 1::4, -1][row_mask[:, 1::4]] == 1).all()
    assert GroundTruthTarget()(dataclasses.replace(assignment, gt_col=None), initial) is None
    # the real assignment's own ground truth: one-hot rows too, the dustbin where the GT is no candidate
    real_target = GroundTruthTarget()(a, initial_rows(a))
    torch.testing.assert_close(real_target.sum(-1)[a.row_mask], torch.ones(int(a.row_mask.sum())))
    assert (real_target[..., -1].bool() == ~(a.topk_index == a.gt_col[..., None]).any(-1) & a.row_mask).all()
