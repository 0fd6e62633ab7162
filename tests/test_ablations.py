"""The ablation presets (``ablations/ablation/<row>.yaml``): each composes, switches exactly the axes of its
row in ../shared/notes/method.md ("What each ablation row switches"), builds at tiny scale and takes one
training-mode forward step with the loss terms of its stages, and (marked slow) trains two optimizer steps on
the synthetic benchmark."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from dmm_align.config import compose
from dmm_align.tables import ablation_presets, load_table_specs
from dmm_align.tasks import build_model
from stage_inputs import TINY_SCALE, two_plane_batch

# untrained tiny weights: keep every row's best entry (dustbin or not), cheap RANSAC budgets
BASE = [*TINY_SCALE, "model.extraction.threshold=-1", "model.extraction.reject_dustbin_rows=false",
        "model.coarse.fallback_pairs=24", "protocol.ransac_iterations=300", "logger=none", "paths.run_dir=/tmp/unused"]

M = "dmm_align.models."
FULL_AXES = {
    "formulation": M + "matching.formulations.PartialDSDustbin",
    "refinement": M + "diffusion.GeometryDiffusion",
    "hinge": M + "hinge.UncertainOffsetHinge",
    "teacher": M + "teacher.BundleUncertaintyTeacher",
    "coupling": M + "loop.FullCoupling",
    "iterations": 1,
}
NO_REFINEMENT = {"refinement": M + "identity.NoRefinement", "iterations": 0}
# row -> the axes it changes from the full model (method.md's table; "=" axes are absent)
EXPECTED = {
    "full": {},
    "t3_diffusion_only": {"teacher": M + "identity.NoTeacher"},
    "t3_distillation_only": NO_REFINEMENT,
    "t3_coexistence": {"coupling": M + "loop.Uncoupled"},
    "t4_strict_ds": {"formulation": M + "matching.formulations.StrictDS", **NO_REFINEMENT},
    "t4_partial_ds": {"formulation": M + "matching.formulations.PartialDS", **NO_REFINEMENT},
    "t4_partial_ds_dustbin": NO_REFINEMENT,
    "t5_without_hinge": {"hinge": M + "identity.NoHinge"},
    "t5_offset3d": {"hinge": M + "hinge.Offset3DHinge"},
    "t5_offset3d_2d": {"hinge": M + "hinge.Offset3D2DHinge"},
    "t6_depth_binary": {"teacher": M + "teacher.DepthBinaryTeacher"},
    "t6_depth_reproj_soft": {"teacher": M + "teacher.DepthReprojSoftTeacher"},
    "t6_bundle_soft": {"teacher": M + "teacher.BundleSoftTeacher"},
    # the 2D3D-MATR-style row of Tables 1-2: the baseline, not a one-axis ablation
    "matr": {"formulation": M + "matching.formulations.MutualTopK", "hinge": M + "identity.NoHinge",
             "teacher": M + "identity.NoTeacher", **NO_REFINEMENT},
}


@functools.cache
def _config(row: str):
    return compose("train", [f"ablation={row}", *BASE])


def _axes(cfg) -> dict[str, object]:
    model = cfg.model
    return {
        "formulation": model.fine.formulation._target_, "refinement": model.refinement._target_,
        "hinge": model.hinge._target_, "teacher": model.teacher._target_, "coupling": model.coupling._target_,
        "iterations": model.loop.iterations,
    }


def test_the_presets_are_the_thirteen_rows_and_the_matr_row() -> None:
    assert ablation_presets() == sorted(EXPECTED)
    assert len(set(EXPECTED) - {"matr"}) == 13


def test_every_preset_is_in_a_table_and_every_table_row_is_a_preset() -> None:
    used = {ablation for spec in load_table_specs().values() for ablation in spec.ablations}
    assert used == set(ablation_presets())


def test_the_full_model_is_dmm_align() -> None:
    full = _config("full")
    assert _axes(full) == FULL_AXES
    plain = compose("train", ["model=dmm_align", *BASE])
    assert _axes(plain) == FULL_AXES
    # the same model but its name (what the runs are grouped by)
    assert {k: v for k, v in full.model.items() if k != "name"} == {k: v for k, v in plain.model.items() if k != "name"}


@pytest.mark.parametrize("row", sorted(EXPECTED))
def test_a_preset_switches_exactly_its_axes(row: str) -> None:
    cfg = _config(row)
    assert cfg.model.name == row
    changed = {axis: value for axis, value in _axes(cfg).items() if value != FULL_AXES[axis]}
    assert changed == EXPECTED[row]


@pytest.mark.parametrize("row", sorted(EXPECTED))
def test_a_preset_builds_and_steps_with_its_stages_losses(row: str) -> None:
    cfg = _config(row)
    torch.manual_seed(0)
    model = build_model(cfg)
    assert model.preset_name == row
    model.train()
    output = model.model_step(two_plane_batch(), "train")
    assert output.loss is not None and math.isfinite(float(output.loss.detach()))
    terms = set(output.loss_terms)
    axes = _axes(cfg)
    assert ("diff" in terms) == (axes["refinement"] != NO_REFINEMENT["refinement"])
    assert ("teacher" in terms) == (axes["teacher"] != M + "identity.NoTeacher")
    assert ("offset" in terms) == (axes["hinge"] != M + "identity.NoHinge")
    assert ("sigma" in terms) == (axes["hinge"] == FULL_AXES["hinge"])



@pytest.fixture(scope="module")
def synthetic_batches() -> list:
    """Two training batches of the synthetic benchmark at the tiny scale (generated into the data cache on
    first use), shared by every preset."""
    from hydra.utils import instantiate

    cfg = compose("train", ["ablation=full", "data=synthetic", "experiment=smoke_train", *BASE])
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("fit")
    loader = iter(datamodule.train_dataloader())
    return [next(loader), next(loader)]


@pytest.mark.slow
@pytest.mark.parametrize("row", sorted(ablation_presets()))
def test_a_preset_trains_two_steps_on_the_synthetic_benchmark(row: str, synthetic_batches: list) -> None:
    """Two Adam steps on two synthetic training batches, every warm-up over: the loss stays finite, each
    trainable stage of the row moves (the teacher too, where there is one), and the distillation term is on
    from the first step exactly where the row has a teacher."""
    axes = _axes(_config(row))
    warmups = []
    if axes["hinge"] != M + "identity.NoHinge":
        warmups.append("model.hinge.pose_warmup_steps=0")
    if axes["teacher"] != M + "identity.NoTeacher":
        warmups.append("model.teacher.warmup_steps=0")
    cfg = compose("train", [f"ablation={row}", "data=synthetic", "experiment=smoke_train", *BASE, *warmups])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    stages = [name for name in ("image_backbone", "point_backbone", "coarse", "refinement", "hinge", "teacher")
              if any(True for _ in getattr(model, name).parameters())]
    before = {name: [p.detach().clone() for p in getattr(model, name).parameters()] for name in stages}
    for batch in synthetic_batches:
        output = model.model_step(batch, "train")
        assert math.isfinite(float(output.loss.detach()))
        assert ("distill" in output.loss_terms) == ("model.teacher.warmup_steps=0" in warmups)
        optimizer.zero_grad()
        output.loss.backward()
        optimizer.step()
    for name in stages:
        moved = any(not torch.equal(p0, p) for p0, p in zip(before[name], getattr(model, name).parameters()))
        assert moved, f"{row}: {name} did not change in two steps"
