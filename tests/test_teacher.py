"""The geometry-conditioned teacher (dmm_align/models/teacher.py) and the coupling axis (dmm_align/models/loop.py):
each Table 6 variant built from its preset, the geometry bundle (GT vs a far pose, failed poses, its gradient
to the pose), the training split (the teacher term trains only the teacher's net, the distill term only the
student and, with full coupling, the pose path), full coupling vs coexistence, evaluation without the teacher
(no call, an inference checkpoint without it, ``dmm-align export``), and no collapse of the student's latent
under the distillation alone.

The densification itself is tests/test_densify.py's.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from dmm_align.checkpoints import CONFIG_KEY, CONFIG_VERSION, CONFIG_VERSION_KEY, inference_checkpoint, read_checkpoint
from dmm_align.cli.main import main as cli_main
from dmm_align.config import compose
from dmm_align.geometry.se3 import se3_exp
from dmm_align.models.base import TeacherInput
from dmm_align.models.identity import NoTeacher
from dmm_align.models.loop import FullCoupling, Uncoupled
from dmm_align.models.teacher import (
    BundleSoftTeacher,
    BundleUncertaintyTeacher,
    DepthBinaryTeacher,
    DepthReprojSoftTeacher,
    GeometryBundle,
    geometry_bundle,
)
from dmm_align.registry import AXES
from dmm_align.tasks import build_model, load_model_from_checkpoint
from dmm_align.types import PoseEstimate
from stage_inputs import TINY_SCALE, two_plane_batch

# untrained tiny weights: keep every row's best entry (dustbin or not), a cheap RANSAC init for the hinge
BASE = [*TINY_SCALE, "model.extraction.threshold=-1", "model.extraction.reject_dustbin_rows=false",
        "model.coarse.fallback_pairs=24", "protocol.ransac_iterations=300", "model.hinge.init_iterations=300",
        "logger=none", "paths.run_dir=/tmp/unused"]
# the pose term and the distillation from the first step
WARM = ("model.hinge.pose_warmup_steps=0", "model.teacher.warmup_steps=0")
# variant -> (class, preset, geometry channels)
VARIANTS = {
    "depth_binary": (DepthBinaryTeacher, "dmm_teacher_depth_binary", 1),
    "depth_reproj_soft": (DepthReprojSoftTeacher, "dmm_teacher_depth_reproj_soft", 2),
    "bundle_soft": (BundleSoftTeacher, "dmm_teacher_bundle_soft", 4),
    "bundle_uncertainty": (BundleUncertaintyTeacher, "dmm_align", 4),
}
FAR = torch.tensor([0.3, -0.2, 0.2, 0.3, 0.2, 0.1])  # a twist that moves the pose far off (~25 deg, ~0.4 m)


# ----------------------------------------------------------------------------------------------------------
# helpers


def _model(preset: str, *overrides: str, seed: int = 0):
    torch.manual_seed(seed)
    return build_model(compose("train", [f"model={preset}", *BASE, *overrides]))


def _pose(transform: torch.Tensor, success=None, source: str = "test") -> PoseEstimate:
    success = torch.ones(transform.shape[0], dtype=torch.bool) if success is None else torch.as_tensor(success)
    return PoseEstimate(transform, success, source)


def _train_step(model, batch, seed: int = 0):
    model.train()
    torch.manual_seed(seed)
    return model.model_step(batch, "train")


def _grads(term: torch.Tensor, model: nn.Module) -> dict[str, torch.Tensor]:
    """Each parameter's gradient of ``term`` (zeros where it does not reach), the graph kept."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    found = torch.autograd.grad(term, [p for _, p in named], retain_graph=True, allow_unused=True)
    return {n: torch.zeros_like(p) if g is None else g for (n, p), g in zip(named, found)}


def _reached(grads: dict[str, torch.Tensor]) -> set[str]:
    return {n for n, g in grads.items() if bool((g != 0).any())}


def _norm(grads: dict[str, torch.Tensor], prefix: str) -> float:
    return float(sum(g.abs().sum() for n, g in grads.items() if n.startswith(prefix)))


@dataclasses.dataclass(frozen=True)
class Stages:
    model: object
    batch: object
    feats: object
    assignment: object
    gt_state: object


@pytest.fixture(scope="module")
def full():
    """The tiny full model (warm-ups 0) and one training step of it on the two-plane batch (with its graph)."""
    model = _model("dmm_align", *WARM)
    batch = two_plane_batch()
    return model, batch, _train_step(model, batch)


@pytest.fixture(scope="module")
def stages(full) -> Stages:
    """encode -> coarse -> fine of the full model in train mode (no grad) and the GT pose's state."""
    model, batch, _ = full
    model.train()
    torch.manual_seed(0)
    with torch.no_grad():
        feats = model.encode(batch)
        assignment = model.fine(batch, feats, model.coarse(batch, feats))
        gt_state = model.geometry(_pose(batch.cloud_to_image, source="gt"), batch, assignment)
    return Stages(model, batch, feats, assignment, gt_state)


def _bundle(stages: Stages, transform: torch.Tensor, success=None) -> GeometryBundle:
    pose = _pose(transform, success)
    state = stages.model.geometry(pose, stages.batch, stages.assignment)
    return geometry_bundle(pose, state, stages.batch, stages.assignment, (12, 16))


def _landing_cells(stages: Stages, out_size=(12, 16)) -> torch.Tensor:
    """(B, 1, h, w) bool: latent cells that some real row's pixel falls in."""
    a, (height, width), (h, w) = stages.assignment, stages.batch.original_size, out_size
    col = (a.pixels[..., 0] * w / width).long().clamp(0, w - 1)
    row = (a.pixels[..., 1] * h / height).long().clamp(0, h - 1)
    flat = ((a.pair_batch[:, None] * h + row) * w + col)[a.row_mask.bool()]
    cells = torch.zeros(stages.batch.batch_size * h * w, dtype=torch.bool)
    cells[flat] = True
    return cells.reshape(-1, 1, h, w)


# ----------------------------------------------------------------------------------------------------------
# 3. the variants


def test_registry_holds_the_table6_rows() -> None:
    assert set(AXES["teacher"].names()) == {"none", *VARIANTS}
    for name, (cls, _, _) in VARIANTS.items():
        assert AXES["teacher"].get(name) is cls
    assert AXES["coupling"].get("full") is FullCoupling and AXES["coupling"].get("uncoupled") is Uncoupled


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_each_variant_builds_from_its_preset(variant: str, stages: Stages) -> None:
    """At tiny scale: the variant's class, full coupling, lambdas for both terms; its net reads z and exactly
    geometry_channels channels of G (= channels(bundle)); its mask is in [0, 1] (depth_binary's binary); its
    forward gives the teacher term, and the distill term only from warmup_steps on."""
    cls, preset, channels = VARIANTS[variant]
    model = _model(preset)
    teacher = model.teacher
    assert type(teacher) is cls and isinstance(model.coupling, FullCoupling)
    assert {"teacher", "distill"} <= set(model.loss_weights)
    assert teacher.geometry_channels == channels
    latent_dim = model.run_config["model"]["teacher"]["latent_dim"]
    assert teacher.net.inp.in_channels == latent_dim + channels
    assert teacher.project.in_channels == model.run_config["scale"]["feature_dim_c"]

    far = se3_exp(FAR).expand(2, 4, 4) @ stages.batch.cloud_to_image
    for bundle in (_bundle(stages, stages.batch.cloud_to_image), _bundle(stages, far)):
        geometry = teacher.channels(bundle)
        assert geometry.shape == (2, channels, 12, 16) and bool(torch.isfinite(geometry).all())
        mask = teacher.mask(bundle)
        assert mask.shape == (2, 1, 12, 16)
        assert float(mask.min()) >= 0 and float(mask.max()) <= 1 and float(mask.max()) > 0
        if variant == "depth_binary":
            assert set(mask.unique().tolist()) <= {0.0, 1.0}

    # the forward on the shared stages (the teacher only: the rest of the model is the same across variants)
    teacher.train()
    pose = _pose(far)
    state = model.geometry(pose, stages.batch, stages.assignment)
    def run(step):
        torch.manual_seed(0)
        inputs = TeacherInput(stages.batch, stages.feats, stages.assignment, pose, state, stages.gt_state, step)
        return teacher(inputs).losses
    assert teacher.warmup_steps == 500
    early, late = run(teacher.warmup_steps - 1), run(teacher.warmup_steps)
    assert set(early) == {"teacher"} and set(late) == {"teacher", "distill"}
    assert all(bool(torch.isfinite(v.detach())) and float(v.detach()) > 0 for v in late.values())
    assert teacher.eval()(TeacherInput(stages.batch, stages.feats, stages.assignment, pose, state, stages.gt_state,
                                       10_000)).losses == {}


# ----------------------------------------------------------------------------------------------------------
# 4. the geometry bundle


def test_bundle_of_the_gt_pose_vs_a_far_pose(stages: Stages) -> None:
    """Where rows land, the residual channel is larger under a far pose than under the GT pose (in nearly
    every cell, and on average); no row, no residual; depth and visibility are the plane's under the GT pose."""
    gt = _bundle(stages, stages.batch.cloud_to_image)
    far = _bundle(stages, se3_exp(FAR).expand(2, 4, 4) @ stages.batch.cloud_to_image)
    land = _landing_cells(stages)
    assert land.any() and (~land).any()
    assert float(far.residual[land].mean()) > float(gt.residual[land].mean()) + 0.3
    assert float((far.residual > gt.residual)[land].float().mean()) > 0.9
    assert bool((gt.residual[~land] == 0).all()) and bool((far.residual[~land] == 0).all())
    for name in ("confidence", "certainty"):
        value = getattr(gt, name)
        assert float(value.min()) >= 0 and float(value.max()) <= 1 and bool((value[~land] == 0).all())
    # the two slanted planes lie ~1.3 .. 3.5 m from the camera and fill the image under the GT pose
    depth = gt.depth * stages.model.teacher.bundle_settings["depth_scale"]
    assert float(depth.min()) > 1.2 and float(depth.max()) < 3.6
    assert float(gt.visibility.min()) > 0.5 and float(gt.visibility.max()) < 1


def test_a_failed_pose_gives_all_zero_channels(stages: Stages) -> None:
    """success False (the identity, as a solver reports a failure) zeroes that sample's channels only."""
    transform = stages.batch.cloud_to_image.clone()
    transform[1] = torch.eye(4)
    bundle = _bundle(stages, transform, success=[True, False])
    for field in dataclasses.fields(GeometryBundle):
        value = getattr(bundle, field.name)
        assert value.shape == (2, 1, 12, 16)
        assert bool((value[1] == 0).all()), field.name
        assert float(value[0].abs().sum()) > 0, field.name
    none = _bundle(stages, stages.batch.cloud_to_image, success=[False, False])
    assert all(bool((getattr(none, f.name) == 0).all()) for f in dataclasses.fields(GeometryBundle))


def test_bundle_is_differentiable_in_the_pose(stages: Stages) -> None:
    """depth.sum() + residual.sum() has a finite, non-zero gradient w.r.t. the transform, through each of the
    two channels alone; confidence and certainty are detached."""
    start = se3_exp(0.3 * FAR).expand(2, 4, 4) @ stages.batch.cloud_to_image
    for channels in (("depth", "residual"), ("depth",), ("residual",), ("visibility",)):
        transform = start.clone().requires_grad_(True)
        bundle = _bundle(stages, transform)
        sum(getattr(bundle, c).sum() for c in channels).backward()
        assert bool(torch.isfinite(transform.grad).all()) and float(transform.grad.abs().sum()) > 0, channels
    transform = start.clone().requires_grad_(True)
    bundle = _bundle(stages, transform)
    assert not bundle.confidence.requires_grad and not bundle.certainty.requires_grad


# ----------------------------------------------------------------------------------------------------------
# 5. the training split


def test_training_emits_both_terms_each_training_its_side(full) -> None:
    """teacher: only teacher.net learns from it (not the image backbone, not the student's projection);
    distill: the image backbone and teacher.project (the student) learn, teacher.net does not."""
    model, _, out = full
    assert {"teacher", "distill", "coarse", "fine", "diff", "pose"} <= set(out.loss_terms)
    for name in ("teacher", "distill"):
        term = out.loss_terms[name]
        assert term.requires_grad and bool(torch.isfinite(term.detach())) and float(term.detach()) > 0
    teacher_grads = _grads(out.loss_terms["teacher"], model)
    reached = _reached(teacher_grads)
    assert reached and all(n.startswith("teacher.net.") for n in reached), sorted(reached)
    assert {n for n in teacher_grads if n.startswith("teacher.net.") and n.endswith("weight")} & reached
    assert _norm(teacher_grads, "image_backbone.") == 0 and _norm(teacher_grads, "teacher.project.") == 0

    distill_grads = _grads(out.loss_terms["distill"], model)
    assert _norm(distill_grads, "image_backbone.") > 0
    assert _norm(distill_grads, "teacher.project.") > 0
    assert _norm(distill_grads, "teacher.net.") == 0


# ----------------------------------------------------------------------------------------------------------
# 6. full coupling vs coexistence


def test_full_coupling_sends_the_distillation_through_the_pose_and_coexistence_does_not(full) -> None:
    """The same weights and seeds: the distill term has the same value under both couplings, but only under
    full coupling does its gradient reach the hinge's input (the final round's correspondence weights) and the
    parameters reached only through the pose (the hinge's heads, the refinement); under coexistence those get
    none. (The fine stage gets none in either: the refinement reads the fine rows detached, so the final
    round's pose depends on the matcher only through the refinement.)"""
    model, batch, out = full
    coexist = _model("dmm_coexistence", *WARM, seed=1)
    assert isinstance(coexist.coupling, Uncoupled) and type(coexist.teacher) is BundleUncertaintyTeacher
    coexist.load_state_dict(model.state_dict())
    out_c = _train_step(coexist, batch)
    # up to the teacher the two steps are the same (with L = 1 the refinement reads round 0's state either way)
    for name in ("coarse", "fine", "diff", "pose", "teacher"):
        torch.testing.assert_close(out_c.loss_terms[name], out.loss_terms[name], rtol=0, atol=0)
    # the distill term's value differs: its pose-path part (the frozen teacher's denoising error under G(T), a
    # non-negative term) is added only where G carries a gradient, so under coexistence it is the SDS part alone
    assert float(out.loss_terms["distill"].detach()) > float(out_c.loss_terms["distill"].detach()) > 0

    # the hinge's input: the final round's correspondence weights
    def hinge_input_grad(output):
        weights = output.rounds[-1].correspondences.weights
        assert weights.requires_grad
        (grad,) = torch.autograd.grad(output.loss_terms["distill"], weights, retain_graph=True, allow_unused=True)
        return 0.0 if grad is None else float(grad.abs().sum())

    assert hinge_input_grad(out) > 0
    assert hinge_input_grad(out_c) == 0
    assert out.rounds[-1].hinge.pose.transform.requires_grad

    full_grads, coexist_grads = _grads(out.loss_terms["distill"], model), _grads(out_c.loss_terms["distill"], coexist)
    for prefix in ("hinge.", "refinement."):
        assert _norm(full_grads, prefix) > 0, prefix
        assert _norm(coexist_grads, prefix) == 0, prefix
    assert _norm(coexist_grads, "image_backbone.") > 0  # the student's score distillation is there in both
    differ = {n for n in full_grads if not torch.equal(full_grads[n], coexist_grads[n])}
    assert differ and all(n.startswith(("hinge.", "refinement.")) for n in differ), sorted(differ)
    assert _norm(full_grads, "fine.") == _norm(coexist_grads, "fine.") == 0


# ----------------------------------------------------------------------------------------------------------
# 7. evaluation and export


def _save_checkpoint(model, path) -> None:
    """A Lightning-style checkpoint: weights, the resolved run config, the layout version, trainer state."""
    torch.save({"state_dict": model.state_dict(), CONFIG_KEY: model.run_config, CONFIG_VERSION_KEY: CONFIG_VERSION,
                "global_step": 10, "epoch": 1, "optimizer_states": [{"state": {}}]}, path)


def _eval(model, batch):
    model.eval()
    torch.manual_seed(0)
    with torch.no_grad():
        return model.model_step(batch, "test")


def test_evaluation_never_runs_the_teacher_and_export_drops_it(tmp_path) -> None:
    model = _model("dmm_align", *WARM)
    batch = two_plane_batch()
    calls = []
    handle = model.teacher.register_forward_hook(lambda *args: calls.append(1))
    try:
        reference = _eval(model, batch)
        assert calls == [] and reference.loss_terms.keys().isdisjoint({"teacher", "distill"})
        _train_step(model, batch)
        assert calls == [1]  # the hook works: training calls the teacher
    finally:
        handle.remove()
    assert reference.pose is not None

    ckpt = tmp_path / "trained.ckpt"
    _save_checkpoint(model, ckpt)
    exported = inference_checkpoint(read_checkpoint(ckpt), ckpt)
    assert set(exported) == {"state_dict", CONFIG_KEY, CONFIG_VERSION_KEY}
    assert not any(k.startswith("teacher.") for k in exported["state_dict"])
    assert set(exported["state_dict"]) == {k for k in model.state_dict() if not k.startswith("teacher.")}
    assert exported[CONFIG_KEY]["model"]["teacher"]["_target_"] == "dmm_align.models.identity.NoTeacher"
    assert model.run_config["model"]["teacher"]["_target_"].endswith("BundleUncertaintyTeacher")  # input unchanged
    path = tmp_path / "inference.ckpt"
    torch.save(exported, path)
    loaded = load_model_from_checkpoint(path)
    assert isinstance(loaded.teacher, NoTeacher) and not list(loaded.teacher.parameters())
    again = _eval(loaded, batch)
    for name in ("pixels", "points", "weights", "batch_index"):
        torch.testing.assert_close(getattr(again.correspondences, name), getattr(reference.correspondences, name),
                                   rtol=0, atol=0)
    torch.testing.assert_close(again.pose.transform, reference.pose.transform, rtol=0, atol=0)
    assert torch.equal(again.pose.success, reference.pose.success)

    # the CLI writes the same file, and refuses to overwrite its input
    out = tmp_path / "sub" / "exported.ckpt"
    assert cli_main(["export", str(ckpt), "--out", str(out)]) == 0
    written = read_checkpoint(out)
    assert set(written["state_dict"]) == set(exported["state_dict"])
    assert all(torch.equal(written["state_dict"][k], v) for k, v in exported["state_dict"].items())
    assert written[CONFIG_KEY] == exported[CONFIG_KEY]
    before = ckpt.read_bytes()
    assert cli_main(["export", str(ckpt), "--out", str(ckpt)]) == 2
    assert ckpt.read_bytes() == before
    assert cli_main(["export", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "x.ckpt")]) == 2


# ----------------------------------------------------------------------------------------------------------
# 8. no collapse under the distillation


def test_distillation_alone_does_not_collapse_the_student() -> None:
    """dmm_distillation_only (the teacher reads round 0's differentiable pose, so the distill term reaches the
    fine stage too), 5 Adam steps (lr 1e-3) on the distill term only: the student moves, its latent keeps
    unit spatial variance per sample and channel (the instance norm), and the fine top-1 does not fall to 0."""
    model = _model("dmm_distillation_only", *WARM)
    batch = two_plane_batch()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = {n: p.detach().clone() for n, p in model.image_backbone.named_parameters()}
    first = None
    for step in range(5):
        out = _train_step(model, batch, seed=0)
        if first is None:
            first = float(out.diagnostics["fine_top1"].detach())
        optimizer.zero_grad()
        out.loss_terms["distill"].backward()
        assert float(sum(p.grad.abs().sum() for p in model.fine.parameters() if p.grad is not None)) > 0
        optimizer.step()
    assert any(not torch.equal(p, before[n]) for n, p in model.image_backbone.named_parameters())
    out = _train_step(model, batch, seed=0)
    with torch.no_grad():
        feats_c = model.encode(batch).img.feats_c
        z = model.teacher.latent(feats_c)
        raw = model.teacher.project(feats_c)
    variance = z.flatten(2).var(-1, unbiased=False)  # (B, Z)
    assert bool(((variance > 0.9) & (variance < 1.1)).all()), variance
    assert float(raw.flatten(2).var(-1).min()) > 1e-3  # far from the norm's eps: the projection did not shrink
    top1 = float(out.diagnostics["fine_top1"].detach())
    assert first > 0 and top1 > 0.5 * first, (first, top1)
