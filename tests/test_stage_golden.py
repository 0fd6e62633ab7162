"""The staged step reproduces the matcher presets' outputs of the commit before it (b2c118d).

``tests/fixtures/golden/stages_b2c118d.pt`` holds, for each Table 4 preset (and the 2D3D-MATR-style baseline)
under three extraction settings, the version-1 model config, its initial weights and its outputs on
:func:`stage_inputs.two_plane_batch`, written by ``make_golden_pre.py`` with that commit's code. Here each is
migrated to the current layout (:mod:`dmm_align.checkpoints`) and rebuilt, and its outputs must agree to float
rounding across CPUs (``RTOL``, ``ATOL``; near-tied top-k candidates may swap). PIR's patch-pair labels changed
definition on purpose (in-pair search) and are checked apart.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from dmm_align.checkpoints import migrate_config, migrate_state_dict
from dmm_align.tasks import load_model_from_checkpoint
from stage_inputs import two_plane_batch

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
# The golden outputs were written on an Intel CPU; another CPU's kernels (AVX2 instead of AVX-512 oneDNN
# paths) round differently: on an AMD EPYC by up to 1.3e-4 relative on the losses and 2.2e-5 absolute on the
# cosines. A refactor that changes what is computed moves them by far more.
RTOL, ATOL = 3e-4, 5e-5
# fine top-k candidates whose logits (nearly) tie may swap ranks between CPUs: at most this share of entries
TIE_SWAPS = 1e-3


@pytest.fixture(scope="module")
def golden() -> dict:
    return torch.load(GOLDEN / "stages_b2c118d.pt", weights_only=True)


def _records() -> list[str]:
    return sorted(torch.load(GOLDEN / "stages_b2c118d.pt", weights_only=True)["records"])


def _model(golden: dict, key: str):
    record = golden["records"][key]
    config = migrate_config({"model": record["model_config"]}, version=1)
    model = instantiate(OmegaConf.create(config).model, _convert_="partial")
    weights = migrate_state_dict(golden["weights"][key.split("/")[0]], version=1)
    result = model.load_state_dict(weights, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    return model, record


def _infer(model, batch):
    """(coarse matches, local assignment, correspondences) of ``model`` in eval mode on ``batch``."""
    model.eval()
    with torch.no_grad():
        feats = model.encode(batch)
        coarse = model.coarse(batch, feats)
        assignment = model.fine(batch, feats, coarse)
        return coarse, assignment, model.extraction(assignment, batch)


def _assert_close(actual: torch.Tensor, expected: torch.Tensor, name: str, keep: torch.Tensor | None = None) -> None:
    """``actual`` equals ``expected`` (within RTOL / ATOL for floats), on the entries ``keep`` when given."""
    assert actual.shape == expected.shape, f"{name}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    actual = actual.to(expected.dtype)
    if keep is not None:
        actual, expected = actual[keep], expected[keep]
    if expected.dtype.is_floating_point:
        torch.testing.assert_close(actual, expected, atol=ATOL, rtol=RTOL, msg=name)
    else:
        assert torch.equal(actual, expected), name


def _assert_topk(assignment, fine: dict) -> None:
    """The fine top-k candidates: the same indices but for a few near-tie swaps, the same logits and weights
    where the indices agree."""
    same = assignment.topk_index == fine["topk_index"]
    assert same.shape == fine["topk_index"].shape
    assert (~same).float().mean() <= TIE_SWAPS, f"topk_index: {int((~same).sum())} of {same.numel()} entries differ"
    for name in ("topk_logits", "topk_weights"):
        _assert_close(getattr(assignment, name), fine[name], name, keep=same)


def _assert_correspondences(actual, expected: dict) -> None:
    for name in ("pixels", "points", "weights", "batch_index"):
        _assert_close(getattr(actual, name).detach(), expected[name], name)


def _assert_pairs(actual, expected: dict, coarse_pairs) -> None:
    _assert_close(actual.img_patch_index, expected["img_patch"], "img_patch")
    _assert_close(actual.pcd_node_index, expected["node"], "node")
    _assert_close(actual.batch_index, expected["batch"], "batch")
    # the coarse GT membership (PIR's old definition) is unchanged; PIR itself reads the in-pair labels
    _assert_close(coarse_pairs.is_inlier, expected["is_inlier_global"], "is_inlier_global")


@pytest.mark.parametrize("key", _records())
def test_inference_outputs_match_the_previous_commit(golden: dict, key: str) -> None:
    model, record = _model(golden, key)
    coarse, assignment, correspondences = _infer(model, two_plane_batch(96, 128))
    expected = record["eval"]
    _assert_correspondences(correspondences, expected["correspondences"])
    _assert_pairs(assignment.patch_pairs, expected["patch_pairs"], coarse.pairs)
    for name, value in expected["diagnostics"].items():
        _assert_close(assignment.diagnostics[name], value, name)
    if "fine" in expected:
        fine = expected["fine"]
        _assert_topk(assignment, fine)
        for name in ("gt_col", "gt_row"):
            _assert_close(getattr(assignment, name), fine[name], name)
        _assert_close(assignment.dustbin, fine["dustbin"], "dustbin")


@pytest.mark.parametrize("key", _records())
def test_training_step_matches_the_previous_commit(golden: dict, key: str) -> None:
    model, record = _model(golden, key)
    batch = two_plane_batch(96, 128)
    model.train()
    torch.manual_seed(1)
    step = model.model_step(batch, "train")
    expected = record["train"]
    assert set(step.loss_terms) == set(expected["losses"])
    for name, value in expected["losses"].items():
        _assert_close(step.loss_terms[name].detach(), value, name)
    _assert_close(step.loss.detach(), expected["loss"], "loss")
    _assert_pairs(step.patch_pairs, expected["patch_pairs"], step.coarse.pairs)
    if "correspondences" in expected:
        _assert_correspondences(step.correspondences, expected["correspondences"])


def test_a_checkpoint_of_the_previous_commit_loads_and_matches() -> None:
    """A Lightning checkpoint written before the staged layout (config version 1) loads through the safe
    loader and matches what that commit's model matched."""
    model = load_model_from_checkpoint(GOLDEN / "partial_ds_dustbin_b2c118d.ckpt")
    expected = torch.load(GOLDEN / "partial_ds_dustbin_b2c118d.outputs.pt", weights_only=True)
    coarse, assignment, correspondences = _infer(model, two_plane_batch(96, 128))
    _assert_correspondences(correspondences, expected["correspondences"])
    _assert_pairs(assignment.patch_pairs, expected["patch_pairs"], coarse.pairs)
    assert model.run_config["model"]["fine"]["formulation"]["_target_"].endswith("PartialDSDustbin")
