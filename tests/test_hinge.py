"""The differentiable geometric hinge (dmm_align/models/hinge.py): its Table 5 options built from the config,
the pose loss's warm-up and its gradient into the matcher, the DPnP pose reported in evaluation, degenerate
rounds, the helpers (padding, pose loss, per-sample gradient clipping), the heads' bounds, and starting a hinge
model from a trained matcher's checkpoint (init_weights).

DPnP's own numerics are tests/test_dpnp.py's.
"""

from __future__ import annotations

import copy
import math
import re

import pytest
import torch
from torch import nn

from dmm_align.checkpoints import CONFIG_KEY, CONFIG_VERSION, CONFIG_VERSION_KEY, CheckpointError
from dmm_align.config import compose
from dmm_align.geometry import apply_transform, project
from dmm_align.models.base import HingeInput
from dmm_align.models.hinge import (
    DPnPHinge,
    MatchHead,
    Offset3D2DHinge,
    Offset3DHinge,
    UncertainOffsetHinge,
    clip_gradient_norm,
    pad_by_sample,
    pose_loss,
)
from dmm_align.models.identity import NoHinge
from dmm_align.registry import AXES
from dmm_align.tasks import build_model, initialize_from_checkpoint
from dmm_align.types import Correspondences
from stage_inputs import TINY_SCALE, two_plane_batch

# untrained tiny weights: keep every row's best entry (dustbin or not), so both samples have matches
BASE = [*TINY_SCALE, "model.extraction.threshold=-1", "model.extraction.reject_dustbin_rows=false",
        "model.coarse.fallback_pairs=24", "protocol.ransac_iterations=300", "logger=none", "paths.run_dir=/tmp/unused"]
# the hinge's heads, per option: (3D offset, 2D offset, uncertainty)
HEADS = {
    "offset3d": (True, False, False),
    "offset3d_2d": (True, True, False),
    "offset3d_2d_uncertainty": (True, True, True),
}
CLASSES = {"offset3d": Offset3DHinge, "offset3d_2d": Offset3D2DHinge, "offset3d_2d_uncertainty": UncertainOffsetHinge}
MATCHER = ("image_backbone", "point_backbone", "fine")


# ----------------------------------------------------------------------------------------------------------
# helpers


def _model(preset: str, *overrides: str, seed: int = 0):
    """A tiny ``preset`` built from the real config (the hinge's RANSAC init at a cheaper budget)."""
    extra = ["model.hinge.init_iterations=300"] if preset.startswith("hinge_") else ["model.hinge.iterations=300"]
    torch.manual_seed(seed)
    return build_model(compose("train", [f"model={preset}", *BASE, *extra, *overrides]))


def _stages(model, batch):
    """Train-mode encode -> coarse -> fine -> extraction: (feats, assignment, correspondences), with grad."""
    model.train()
    torch.manual_seed(0)
    feats = model.encode(batch)
    coarse = model.coarse(batch, feats)
    assignment = model.fine(batch, feats, coarse)
    return feats, assignment, model.extraction(assignment, batch)


def _subset(corr: Correspondences, index: torch.Tensor, pixels: torch.Tensor | None = None) -> Correspondences:
    """The correspondences at ``index`` (entries kept), optionally with other pixels."""
    return Correspondences(
        corr.pixels[index] if pixels is None else pixels, corr.points[index], corr.weights[index],
        corr.batch_index[index], None if corr.entries is None else corr.entries[index],
    )


def _gt_pixels(batch, corr: Correspondences) -> torch.Tensor:
    """(K, 2) exact projections of the correspondences' points under their sample's GT pose."""
    cam = apply_transform(corr.points[:, None], batch.cloud_to_image[corr.batch_index])[:, 0]
    pixels, _ = project(cam[:, None], batch.intrinsics[corr.batch_index])
    return pixels[:, 0]


def _grad_norm(module: nn.Module) -> float:
    """Sum of |grad| over a module's parameters (0 where none has a gradient)."""
    return float(sum(p.grad.abs().sum() for p in module.parameters() if p.grad is not None))


def _hinge_call(hinge, batch, feats, assignment, corr, *, pose_needed=True, step=0, initial=None):
    return hinge(HingeInput(batch, feats, assignment, corr, initial, pose_needed, step))


# ----------------------------------------------------------------------------------------------------------
# 1. the options


def test_registry_holds_the_table5_rows() -> None:
    """The hinge axis is exactly none + the three DPnP options tested here (a new option needs a row in HEADS)."""
    assert set(AXES["hinge"].names()) == {"none", *HEADS}
    assert AXES["hinge"].get("none") is NoHinge
    for name, cls in CLASSES.items():
        assert AXES["hinge"].get(name) is cls and issubclass(cls, DPnPHinge)


@pytest.mark.parametrize("option", sorted(HEADS))
def test_each_option_builds_from_its_preset_with_its_heads(option: str) -> None:
    """hinge_<option> at tiny scale builds the registered class with exactly its heads, each reading
    [f_i, f_j, x_j, K^-1 u_i] (2 C + 6) of the fine width, and has a lambda for every term it can emit."""
    model = _model(f"hinge_{option}")
    hinge = model.hinge
    assert type(hinge) is CLASSES[option]
    width = 2 * model.run_config["scale"]["feature_dim_f"] + 6
    for head, wanted, out_dim in zip((hinge.offset_3d, hinge.offset_2d, hinge.uncertainty), HEADS[option], (3, 2, 1)):
        assert (head is not None) == wanted
        if wanted:
            assert isinstance(head, MatchHead)
            assert head.mlp[0].in_features == width and head.mlp[-1].out_features == out_dim
    expected_terms = {"pose", "offset"} | ({"sigma"} if HEADS[option][2] else set())
    assert expected_terms <= set(model.loss_weights)
    assert hinge.pose_warmup_steps == model.run_config["model"]["hinge"]["pose_warmup_steps"] > 0


# ----------------------------------------------------------------------------------------------------------
# 2. the pose loss in training


def test_pose_loss_waits_for_the_warmup() -> None:
    """Before pose_warmup_steps (global_step 0 < 300) a training step has the heads' terms but no pose term and
    solves no pose nothing reads; the switch is at step == pose_warmup_steps and never in evaluation."""
    model = _model("hinge_offset3d_2d_uncertainty")
    out = model.train().model_step(two_plane_batch(), "train")
    assert model.global_step == 0 < model.hinge.pose_warmup_steps
    assert "pose" not in out.loss_terms and {"offset", "sigma"} <= set(out.loss_terms)
    assert out.rounds[0].hinge.pose is None
    warmup = model.hinge.pose_warmup_steps
    assert not model.hinge.pose_loss_on(warmup - 1) and model.hinge.pose_loss_on(warmup)
    assert not model.hinge.eval().pose_loss_on(10 * warmup)


def test_pose_loss_after_the_warmup_trains_the_matcher_and_the_heads() -> None:
    """With pose_warmup_steps=0 a training step has a finite pose term; its gradient alone reaches both
    backbones and the fine stage (through the weights: the heads read detached features) and the heads'
    last layers (the zero-initialized ones; the layers before them get none until those move)."""
    model = _model("hinge_offset3d_2d_uncertainty", "model.hinge.pose_warmup_steps=0")
    out = model.train().model_step(two_plane_batch(), "train")
    assert {"pose", "offset", "sigma"} <= set(out.loss_terms)
    pose_term = out.loss_terms["pose"]
    assert pose_term.requires_grad and torch.isfinite(pose_term) and float(pose_term.detach()) > 0
    assert out.rounds[0].hinge.pose.success.any()
    assert torch.isfinite(out.loss)
    pose_term.backward()
    for name in MATCHER:
        assert _grad_norm(getattr(model, name)) > 0, f"no gradient of L_pose reaches model.{name}"
    for head in (model.hinge.offset_3d, model.hinge.offset_2d, model.hinge.uncertainty):
        assert _grad_norm(head.mlp[-1]) > 0
    assert _grad_norm(model.coarse) == 0  # the pose loss does not pass the coarse stage


def test_pose_loss_reaches_the_matcher_only_through_the_weights() -> None:
    """The same round with the weights detached: the pose loss's gradient still trains the heads, but no longer
    reaches the backbones (detach_features: the heads' inputs carry no gradient). The heads' last layers are
    moved off zero first (as after some training), else no gradient could pass the heads anyway."""
    model = _model("hinge_offset3d_2d_uncertainty", "model.hinge.pose_warmup_steps=0")
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for head in (model.hinge.offset_3d, model.hinge.offset_2d, model.hinge.uncertainty):
            head.mlp[-1].weight.copy_(0.01 * torch.randn(head.mlp[-1].weight.shape, generator=generator))
    batch = two_plane_batch()
    feats, assignment, corr = _stages(model, batch)
    backbones = [p for name in ("image_backbone", "point_backbone") for p in getattr(model, name).parameters()]
    heads = list(model.hinge.offset_3d.mlp[-1].parameters())

    def grads(correspondences):
        term = _hinge_call(model.hinge, batch, feats, assignment, correspondences).losses["pose"]
        found = torch.autograd.grad(term, backbones + heads, retain_graph=True, allow_unused=True)
        size = [0.0 if g is None else float(g.abs().sum()) for g in found]
        return sum(size[: len(backbones)]), sum(size[len(backbones):])

    live_backbones, live_heads = grads(corr)
    detached = Correspondences(corr.pixels, corr.points, corr.weights.detach(), corr.batch_index, corr.entries)
    dead_backbones, dead_heads = grads(detached)
    assert live_backbones > 0 and live_heads > 0
    assert dead_backbones == 0 and dead_heads > 0


def test_no_hinge_has_no_pose_term_and_no_gradient() -> None:
    """partial_ds_dustbin (hinge none): no pose term, no parameters; a round's pose, when one is needed, is
    RANSAC's and carries no gradient although the weights do."""
    model = _model("partial_ds_dustbin")
    assert isinstance(model.hinge, NoHinge) and not list(model.hinge.parameters())
    batch = two_plane_batch()
    out = model.train().model_step(batch, "train")
    assert "pose" not in out.loss_terms and out.rounds[0].hinge.pose is None
    feats, assignment, corr = _stages(model, batch)
    assert corr.weights.requires_grad
    result = _hinge_call(model.hinge, batch, feats, assignment, corr)
    assert result.pose.source == "ransac" and not result.pose.transform.requires_grad
    assert result.losses == {}


# ----------------------------------------------------------------------------------------------------------
# 3. evaluation


@pytest.mark.parametrize("preset", ["hinge_offset3d", "partial_ds_dustbin"])
def test_evaluation_reports_the_dpnp_pose_beside_ransac(preset: str) -> None:
    """A hinge preset's test step carries its DPnP pose in extra_poses["dpnp"] ((B, 4, 4), finite, source dpnp)
    beside the protocol's RANSAC pose, and no hinge loss; without a hinge there is no extra pose."""
    model = _model(preset).eval()
    with torch.no_grad():
        out = model.model_step(two_plane_batch(), "test")
    assert out.pose.source == "ransac" and out.pose.transform.shape == (2, 4, 4)
    assert out.rounds[0].hinge.losses == {}
    if preset == "partial_ds_dustbin":
        assert out.extra_poses == {}
        return
    assert set(out.extra_poses) == {"dpnp"}
    dpnp_pose = out.extra_poses["dpnp"]
    assert dpnp_pose.source == "dpnp" and dpnp_pose.transform.shape == (2, 4, 4)
    assert torch.isfinite(dpnp_pose.transform).all()
    assert dpnp_pose.success.shape == (2,) and dpnp_pose.success.dtype == torch.bool
    assert dpnp_pose is out.rounds[-1].hinge.pose


# ----------------------------------------------------------------------------------------------------------
# 4. degenerate rounds


@pytest.mark.parametrize("training", [True, False])
def test_empty_correspondences_are_a_failed_pose_not_a_crash(training: bool) -> None:
    """No correspondences at all: both samples fail, the transforms are finite, the losses (pose, offset, sigma
    in training; none in evaluation) are finite, and the total backpropagates."""
    model = _model("hinge_offset3d_2d_uncertainty", "model.hinge.pose_warmup_steps=0")
    hinge = model.hinge.train(training)
    batch = two_plane_batch()
    result = _hinge_call(hinge, batch, None, None, Correspondences.empty())
    assert result.pose.success.tolist() == [False, False]
    assert result.pose.transform.shape == (2, 4, 4) and torch.isfinite(result.pose.transform).all()
    assert set(result.losses) == ({"pose", "offset", "sigma"} if training else set())
    assert all(torch.isfinite(v) for v in result.losses.values())
    if training:
        sum(result.losses.values()).backward()
        assert all(p.grad is None or torch.isfinite(p.grad).all() for p in hinge.parameters())


@pytest.mark.parametrize("count", [0, 3])
def test_a_sample_with_under_four_matches_fails_alone(count: int) -> None:
    """Sample 0 has 200 exact matches, sample 1 only ``count``: sample 1 is a counted failure (success False,
    finite transform), sample 0 is solved (at GT), the losses are finite and their gradient is finite."""
    model = _model("hinge_offset3d_2d_uncertainty", "model.hinge.pose_warmup_steps=0")
    batch = two_plane_batch()
    feats, assignment, corr = _stages(model, batch)
    index = torch.cat([torch.nonzero(corr.batch_index == b)[:n, 0] for b, n in ((0, 200), (1, count))])
    picked = _subset(corr, index)
    picked = _subset(picked, torch.arange(len(picked)), _gt_pixels(batch, picked))
    weights = picked.weights.detach().clone().requires_grad_()
    picked = Correspondences(picked.pixels, picked.points, weights, picked.batch_index, picked.entries)
    result = _hinge_call(model.hinge, batch, feats, assignment, picked)
    assert result.pose.success.tolist() == [True, False]
    assert torch.isfinite(result.pose.transform).all()
    torch.testing.assert_close(result.pose.transform[0], batch.cloud_to_image[0], atol=1e-3, rtol=0)
    assert set(result.losses) == {"pose", "offset", "sigma"}
    assert all(torch.isfinite(v) for v in result.losses.values())
    sum(result.losses.values()).backward()
    assert torch.isfinite(weights.grad).all()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.hinge.parameters())


# ----------------------------------------------------------------------------------------------------------
# 5. the helpers


def test_pad_by_sample_round_trip_and_gradient() -> None:
    """Unsorted packed matches of 4 samples (one empty) -> (B, K, .) with K the largest count, padding weight 0,
    each sample's matches in packed order; padded[slot] is the packed input, and the gradient comes back."""
    batch_index = torch.tensor([2, 0, 2, 3, 2, 0])
    generator = torch.Generator().manual_seed(0)
    pixels = torch.randn(6, 2, generator=generator, requires_grad=True)
    points = torch.randn(6, 3, generator=generator, requires_grad=True)
    weights = torch.rand(6, generator=generator) + 0.1
    padded = pad_by_sample(pixels, points, weights, batch_index, 4)
    assert padded.pixels.shape == (4, 3, 2) and padded.points.shape == (4, 3, 3) and padded.weights.shape == (4, 3)
    for name, packed in (("pixels", pixels), ("points", points), ("weights", weights)):
        assert torch.equal(getattr(padded, name).flatten(0, 1)[padded.slot], packed), name
    assert torch.equal(padded.slot // 3, batch_index)
    assert padded.slot.tolist() == [6, 0, 7, 9, 8, 1]  # stable: sample 2's matches in packed order
    assert (padded.weights > 0).sum(1).tolist() == [2, 0, 3, 1]
    upstream = torch.randn(4, 3, 2, generator=generator)
    (padded.pixels * upstream).sum().backward()
    assert torch.equal(pixels.grad, upstream.flatten(0, 1)[padded.slot])

    empty = pad_by_sample(torch.zeros(0, 2), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.long), 2)
    assert empty.weights.shape == (2, 1) and not empty.weights.any() and empty.slot.numel() == 0


def test_pose_loss_is_frobenius_plus_translation() -> None:
    """0 at GT; a 90-degree turn about z and a (1, 2, 2) shift: ||I - Rz||_F^2 + ||t - t'||^2 = 4 + 9."""
    turn = torch.eye(4)
    turn[:3, :3] = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    turn[:3, 3] = torch.tensor([0.0, 0, 1])
    shifted = torch.eye(4)
    shifted[:3, 3] = torch.tensor([1.0, 2, 3])
    target = torch.stack([turn, turn])
    values = pose_loss(torch.stack([turn, shifted]), target)
    torch.testing.assert_close(values, torch.tensor([0.0, 13.0]))


def _clipped_grads(max_norm, *upstream: torch.Tensor) -> list[torch.Tensor]:
    """The gradients reaching the inputs of clip_gradient_norm when ``upstream`` flows back into its outputs."""
    inputs = [torch.ones_like(g, requires_grad=True) for g in upstream]
    outputs = clip_gradient_norm(max_norm, *inputs)
    assert all(torch.equal(o, i) for o, i in zip(outputs, inputs))
    sum((o * g).sum() for o, g in zip(outputs, upstream)).backward()
    return [i.grad for i in inputs]


def test_clip_gradient_norm_clips_each_sample_jointly() -> None:
    """Sample 0 (joint norm 0.5 < 1) keeps its gradient exactly; sample 1 (joint norm 13 over both tensors) is
    scaled to norm 1 in the same direction; None is the identity (same tensors, gradient untouched)."""
    a = torch.tensor([[0.3, 0.0, 0.0], [3.0, 4.0, 0.0]])
    b = torch.tensor([[0.0, 0.4], [12.0, 0.0]])
    ga, gb = _clipped_grads(1.0, a, b)
    assert torch.equal(ga[0], a[0]) and torch.equal(gb[0], b[0])
    joint = torch.cat([ga[1], gb[1]])
    torch.testing.assert_close(joint.norm(), torch.tensor(1.0))
    torch.testing.assert_close(joint, torch.cat([a[1], b[1]]) / 13.0)

    x = torch.ones(2, 3, requires_grad=True)
    (y,) = clip_gradient_norm(None, x)
    assert y is x
    (ga,) = _clipped_grads(None, 100 * a)
    assert torch.equal(ga, 100 * a)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_clip_gradient_norm_zeroes_a_non_finite_sample(bad: float) -> None:
    """A sample whose gradient is not finite gets a zero gradient (as documented); the other keeps its own."""
    upstream = torch.tensor([[bad, 1.0, 1.0], [0.1, 0.1, 0.1]])
    (grad,) = _clipped_grads(1.0, upstream)
    assert torch.equal(grad[1], upstream[1])
    assert torch.equal(grad[0], torch.zeros(3))


# ----------------------------------------------------------------------------------------------------------
# 6. the heads


def _heads_input(model):
    """A hinge input of 100 real matches per sample, its heads' features included (no pose solved)."""
    batch = two_plane_batch()
    feats, assignment, corr = _stages(model, batch)
    index = torch.cat([torch.nonzero(corr.batch_index == b)[:100, 0] for b in (0, 1)])
    return HingeInput(batch, feats, assignment, _subset(corr, index).detach(), None, False, 0)


def test_new_heads_predict_no_offset_and_sigma_0() -> None:
    """Zero-initialized last layers: a new hinge predicts zero offsets and sigma = sigma_0 (the config's), so
    it passes the correspondences through unchanged (a plain weighted DPnP)."""
    model = _model("hinge_offset3d_2d_uncertainty")
    inputs = _heads_input(model)
    result = model.hinge(inputs)
    assert result.pose is None  # no pose needed, the warm-up not over
    assert torch.equal(result.offsets_3d, torch.zeros(200, 3)) and torch.equal(result.offsets_2d, torch.zeros(200, 2))
    sigma_0 = model.run_config["model"]["hinge"]["sigma_0"]
    torch.testing.assert_close(result.log_sigma, torch.full((200,), math.log(sigma_0)))
    assert torch.equal(result.correspondences.pixels, inputs.correspondences.pixels)
    assert torch.equal(result.correspondences.points, inputs.correspondences.points)
    assert torch.equal(MatchHead(16, 3)(torch.randn(5, 38)), torch.zeros(5, 3))


def test_heads_without_assignment_entries_are_a_clear_error() -> None:
    """Correspondences that do not say which assignment entry they came from (entries None) cannot feed the
    heads: a ValueError that names the extraction to use, not an index error."""
    model = _model("hinge_offset3d")
    inputs = _heads_input(model)
    corr = inputs.correspondences
    anonymous = Correspondences(corr.pixels, corr.points, corr.weights, corr.batch_index)
    with pytest.raises(ValueError, match="best_per_row"):
        model.hinge(HingeInput(inputs.batch, inputs.feats, inputs.assignment, anonymous, None, False, 0))


def test_offsets_and_sigma_are_bounded() -> None:
    """Last layers set large: every offset stays within offset_scale_3d / offset_scale_2d per axis (and reaches
    near it), log sigma within [log sigma_min, log sigma_max]; the corrected matches are input + offsets."""
    model = _model("hinge_offset3d_2d_uncertainty")
    inputs = _heads_input(model)
    hinge = copy.deepcopy(model.hinge)
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for head in (hinge.offset_3d, hinge.offset_2d, hinge.uncertainty):
            last = head.mlp[-1]
            last.weight.copy_(1000 * torch.randn(last.weight.shape, generator=generator))
            last.bias.copy_(1000 * torch.randn(last.bias.shape, generator=generator))
    result = hinge(inputs)
    for offsets, scale in ((result.offsets_3d, hinge.offset_scale_3d), (result.offsets_2d, hinge.offset_scale_2d)):
        assert offsets.abs().max() <= scale and offsets.abs().max() > 0.9 * scale
    low, high = hinge.log_sigma_bounds
    assert torch.allclose(torch.tensor(hinge.log_sigma_bounds), torch.tensor([math.log(0.5), math.log(1000.0)]))
    assert ((result.log_sigma >= low) & (result.log_sigma <= high)).all()
    assert result.log_sigma.max() - result.log_sigma.min() > 1  # not one constant
    corr = inputs.correspondences
    torch.testing.assert_close(result.correspondences.points, corr.points + result.offsets_3d)
    torch.testing.assert_close(result.correspondences.pixels, corr.pixels + result.offsets_2d)
    assert torch.equal(result.correspondences.weights, corr.weights)


# ----------------------------------------------------------------------------------------------------------
# 7. init_weights


def _save_checkpoint(model, path, state_dict=None) -> dict:
    """A Lightning-style checkpoint of ``model``: weights, the resolved run config, the layout version."""
    state = dict(model.state_dict() if state_dict is None else state_dict)
    torch.save({"state_dict": state, CONFIG_KEY: model.run_config, CONFIG_VERSION_KEY: CONFIG_VERSION,
                "global_step": 10, "epoch": 1}, path)
    return state


def test_init_weights_loads_the_matcher_and_keeps_the_new_hinge(tmp_path) -> None:
    """A trained partial_ds_dustbin checkpoint into hinge_offset3d: only the hinge (another class) is left at
    its initialization and named; every matcher weight is the checkpoint's."""
    trained = _model("partial_ds_dustbin")
    generator = torch.Generator().manual_seed(1)
    params = dict(trained.named_parameters())
    state = {key: value + torch.randn(value.shape, generator=generator) if key in params else value
             for key, value in trained.state_dict().items()}
    path = tmp_path / "matcher.ckpt"
    saved = _save_checkpoint(trained, path, state)

    model = _model("hinge_offset3d")
    hinge_before = {k: v.clone() for k, v in model.hinge.state_dict().items()}
    assert any(not torch.equal(model.state_dict()[k], v) for k, v in saved.items())
    assert initialize_from_checkpoint(model, path) == ["hinge"]
    now = model.state_dict()
    assert set(saved) == {k for k in now if not k.startswith("hinge.")}
    for key, value in saved.items():
        assert torch.equal(now[key], value), key
    assert all(torch.equal(v, hinge_before[k]) for k, v in model.hinge.state_dict().items())
    assert model.initialized_from == str(path)


def test_init_weights_of_another_width_names_the_file(tmp_path) -> None:
    """A checkpoint whose fine weights have another shape (feature_dim_f 8, not 16): CheckpointError with the path."""
    other = _model("partial_ds_dustbin", "scale.feature_dim_f=8")
    path = tmp_path / "narrow.ckpt"
    _save_checkpoint(other, path)
    with pytest.raises(CheckpointError, match=re.escape(str(path))):
        initialize_from_checkpoint(_model("hinge_offset3d"), path)


def test_init_weights_needs_the_run_config(tmp_path) -> None:
    """A model built without its run config cannot be compared stage by stage: a clear error, nothing loaded."""
    from dmm_align.tasks import initialize_from_checkpoint

    model = _model("hinge_offset3d")
    model.run_config = None
    with pytest.raises(ValueError, match="build_model"):
        initialize_from_checkpoint(model, tmp_path / "missing.ckpt")
