"""The dmm-align command: help texts, components, errors, and the run folder contract."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import run_task
from dmm_align.checkpoints import CheckpointError
from dmm_align.cli.main import main
from dmm_align.paths import REPO_ROOT
from dmm_align.tasks import load_model_from_checkpoint

CLI = [sys.executable, "-m", "dmm_align.cli.main"]


def test_top_level_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    for command in ("train", "eval", "components", "prepare"):
        assert command in out


def test_train_help_lists_config_groups() -> None:
    result = subprocess.run([*CLI, "train", "--help"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    for group in ("data:", "model:", "scale:", "trainer:", "logger:", "protocol:", "model/formulation:",
                  "model/extraction:", "model/coarse:", "model/fine:", "model/teacher:"):
        assert group in result.stdout
    assert "dmm-align train" in result.stdout


def test_eval_rejects_a_misspelled_key() -> None:
    result = subprocess.run([*CLI, "eval", "data.raw_rot=x"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert result.returncode != 0
    assert "data.raw_rot" in result.stderr


def test_eval_rejects_an_unknown_option() -> None:
    result = subprocess.run([*CLI, "eval", "model=nope"], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert result.returncode != 0
    assert "model/nope" in result.stderr and "oracle" in result.stderr


def test_components_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["components", "formulation"]) == 0
    out = capsys.readouterr().out
    for option in ("random", "mutual_topk", "strict_ds", "partial_ds", "partial_ds_dustbin"):
        assert option in out
    assert main(["components", "extraction"]) == 0
    out = capsys.readouterr().out
    for option in ("best_per_row", "oracle", "random"):
        assert option in out


def test_eval_with_a_missing_data_root_names_it(tmp_path: Path) -> None:
    from dmm_align.data.errors import DataError

    with pytest.raises(DataError, match="index.json: pair index not found"):
        run_task("eval", ["model=oracle", f"data.root={tmp_path / 'missing'}"], tmp_path / "run")



def test_eval_on_val_with_validation_switched_off_says_which_key(tmp_path: Path) -> None:
    # the demo's experiment sets trainer.limit_val_batches=0: evaluating its val split must say so up front
    with pytest.raises(ValueError, match=r"split=val: trainer\.limit_val_batches is 0"):
        run_task("eval", ["experiment=demo", "split=val"], tmp_path / "run")
    assert not (tmp_path / "run").exists()

SMOKE = ["model=matr_baseline", "trainer=smoke", "trainer.max_epochs=10", "data.max_pairs.val=2", "data.max_pairs.test=2",
         "test_ransac_iterations=500", "model.val_ransac_iterations=200"]


@pytest.mark.slow
def test_train_resume_and_eval_from_checkpoint(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    summary = run_task("train", [*SMOKE, "trainer.max_steps=2"], run_dir)
    assert summary["num_pairs"] == 2
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file() and (run_dir / "metrics.json").is_file() and (run_dir / "metrics_val.json").is_file()
    assert torch.load(checkpoint, map_location="cpu", weights_only=False)["global_step"] == 2

    run_task("train", [*SMOKE, "trainer.max_steps=4"], run_dir)  # same folder: resumes at step 2
    assert torch.load(checkpoint, map_location="cpu", weights_only=False)["global_step"] == 4

    eval_dir = tmp_path / "eval"
    run_task("eval", [f"ckpt_path={checkpoint}", "model=oracle", "data.max_pairs.test=2",
                                "test_ransac_iterations=500"], eval_dir)
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    # the model came from the checkpoint (a patch matcher: PIR is defined), not from the oracle preset
    assert metrics["num_pairs"] == 2 and metrics["overall"]["PIR"] is not None

    # a random fine stage on the same checkpoint: the same coarse stage (PIR), and val writes metrics_val.json
    chance_dir = tmp_path / "fine_chance"
    run_task("eval", [f"ckpt_path={checkpoint}", "fine_chance=true", "split=val", "data.max_pairs.val=2"], chance_dir)
    learned_val = json.loads((run_dir / "metrics_val.json").read_text())
    chance_val = json.loads((chance_dir / "metrics_val.json").read_text())
    assert chance_val["split"] == "val" and chance_val["num_pairs"] == 2
    assert chance_val["overall"]["PIR"] == pytest.approx(learned_val["overall"]["PIR"])

    # weights of an older module layout: the error names the file and the keys that do not fit
    stored = torch.load(checkpoint, map_location="cpu", weights_only=False)
    stored["state_dict"]["matching.offset"] = torch.zeros(())
    old_checkpoint = tmp_path / "old.ckpt"
    torch.save(stored, old_checkpoint)
    with pytest.raises(CheckpointError, match=r"old\.ckpt: checkpoint weights do not fit .*unexpected \['matching\.offset'\]"):
        load_model_from_checkpoint(old_checkpoint)
