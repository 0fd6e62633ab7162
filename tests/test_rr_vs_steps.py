"""``benchmarks/rr_vs_steps.py``: which milestones it tests, with which overrides, and what it summarizes."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
import yaml

from dmm_align.metrics.report import PAIRS_FILE, write_pairs_jsonl
from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import rr_vs_steps  # noqa: E402

OVERRIDES = ["experiment=bench_redkitchen_long", "model=matr_baseline", "data=redkitchen",
             "data.raw_root=/data/redkitchen", "seed=1", "trainer.val_check_interval=1000000",
             "callbacks=milestones", "+callbacks.extra.every_n_train_steps=5"]


def _write_results(folder: Path, step: int, seed: int, registered: list[bool], ir: list[float]) -> None:
    rows = [{"pair_id": f"kitchen/p{i:02d}", "scene": "7scenes-kitchen", "seed": seed, "step": step, "IR": ir[i],
             "PIR": 0.5 if registered[i] else 0.25, "correspondences": 100 if registered[i] else 50,
             "patch_pairs": 10, "RMSE": 0.01 if registered[i] else 0.5, "RRE_deg": 1.0, "RTE_m": 0.01,
             "registered": registered[i], "pose_source": "ransac"} for i in range(len(registered))]
    folder.mkdir(parents=True, exist_ok=True)
    write_pairs_jsonl(folder / PAIRS_FILE, rows)
    rr = sum(registered) / len(registered)
    document = {
        "schema": 2, "split": "test", "pose_source": "ransac", "correspondences": None,
        "thresholds": {"preset": "matr", "inlier_m": 0.05, "fmr_ratio": 0.1, "rmse_m": 0.1, "max_depth_m": 6.0,
                       "mask_invalid_depth": False},
        "overall": {"IR": sum(ir) / len(ir), "FMR": 1.0, "RR": rr, "PIR": 0.4},
        "per_scene": {"7scenes-kitchen": {"IR": sum(ir) / len(ir), "FMR": 1.0, "RR": rr, "PIR": 0.4}},
        "num_pairs": len(registered), "num_failed": 0, "data": None, "pairs": PAIRS_FILE,
    }
    (folder / "metrics.json").write_text(json.dumps(document))


def _training_run(root: Path, seed: int, registered_at: dict[int, list[bool] | None]) -> Path:
    """A run folder with a milestone per step of ``registered_at``, each tested in steps/step-N with those
    registrations (None: not tested yet)."""
    run = root / f"s{seed}"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([o.replace("seed=1", f"seed={seed}") for o in OVERRIDES]))
    (run / "config.yaml").write_text(yaml.safe_dump({"seed": seed, "model": {"name": "matr_baseline"},
                                                     "data": {"name": "redkitchen"}}))
    (run / "milestones").mkdir()
    for step, registered in registered_at.items():
        checkpoint = run / "milestones" / f"epoch=0-step={step}.ckpt"
        checkpoint.write_bytes(b"")
        os.utime(checkpoint, (1, 1))  # older than the results written below
        if registered is not None:
            ir = [0.3 if r else 0.02 for r in registered]
            _write_results(run / "steps" / f"step-{step}", 0, seed, registered, ir)
    return run


def test_the_evaluations_repeat_the_runs_data_and_protocol_only(tmp_path: Path) -> None:
    run = _training_run(tmp_path, 3, {})
    assert rr_vs_steps.eval_overrides(run) == ["experiment=bench_redkitchen_long", "data=redkitchen",
                                               "data.raw_root=/data/redkitchen", "seed=3"]
    (run / ".hydra" / "overrides.yaml").write_text("a: mapping")
    with pytest.raises(SystemExit, match="overrides.yaml: expected a list"):
        rr_vs_steps.eval_overrides(run)


def test_only_untested_milestones_are_evaluated(tmp_path: Path) -> None:
    run = _training_run(tmp_path, 0, {1000: [True, False], 2000: [True, True], 3000: None})
    pending = rr_vs_steps.pending_evaluations([run], ["data.max_pairs.test=null"])
    assert list(pending) == [run / "steps" / "step-3000"]
    assert pending[run / "steps" / "step-3000"] == [
        "experiment=bench_redkitchen_long", "data=redkitchen", "data.raw_root=/data/redkitchen", "seed=0",
        "data.max_pairs.test=null", f"ckpt_path='{run / 'milestones' / 'epoch=0-step=3000.ckpt'}'",
        f"hydra.run.dir={run / 'steps' / 'step-3000'}", "logger=none", "trainer.enable_progress_bar=false"]
    # a checkpoint rewritten after its test is tested again
    os.utime(run / "milestones" / "epoch=0-step=1000.ckpt")
    assert run / "steps" / "step-1000" in rr_vs_steps.pending_evaluations([run])


def test_the_curve_has_each_common_step_with_seeds_interval_and_the_failed_pairs_profile(tmp_path: Path) -> None:
    runs = [_training_run(tmp_path, 0, {1000: [True, False, False, False], 2000: [True, True, True, False]}),
            _training_run(tmp_path, 1, {1000: [False, False, False, False], 2000: [True, True, False, False]})]
    steps = rr_vs_steps.curve(runs, resamples=500)
    assert [s["step"] for s in steps] == [1000, 2000]
    last = steps[1]
    assert last["RR"]["per_seed"] == [0.75, 0.5] and last["RR"]["mean"] == pytest.approx(0.625)
    low, high = last["RR"]["interval"]
    assert low <= 0.625 <= high and high - low > 0
    assert last["num_pairs"] == 4 and last["seeds"] == 2
    profile = last["profile"]
    assert profile["registered"] == {"pairs": 5, "PIR": 0.5, "IR": 0.3, "correspondences": 100.0, "inliers": 30.0,
                                     "RMSE": 0.01}
    assert profile["failed"] == {"pairs": 3, "PIR": 0.25, "IR": 0.02, "correspondences": 50.0, "inliers": 1.0,
                                 "RMSE": 0.5, "near_misses": 0}
    assert rr_vs_steps.failure_profile([{"registered": False, "RMSE": 0.15, "IR": None, "PIR": None,
                                         "correspondences": 3}], 0.1)["failed"]["near_misses"] == 1
    record = {"name": "kitchen matr", "seeds": [0, 1], "num_pairs": 4, "steps": steps, "trained_at": "abc1234",
              "git_commit": "def5678", "machine": "a CPU", "command": "python benchmarks/rr_vs_steps.py ..."}
    text = rr_vs_steps.markdown([record])
    assert "## kitchen matr" in text and "| 2000 | 19.5 | 100.0 | 62.5 (75.0 / 50.0) |" in text
    assert "| 1000 | failed | 7 | 25.0 | 2.0 | 50 | 1 | 0.500 | 0 |" in text


def test_a_step_missing_from_one_seed_is_left_out(tmp_path: Path) -> None:
    runs = [_training_run(tmp_path, 0, {1000: [True], 2000: [True]}),
            _training_run(tmp_path, 1, {1000: [False], 2000: None})]
    assert [s["step"] for s in rr_vs_steps.curve(runs, resamples=0)] == [1000]


def test_callbacks_milestones_keeps_a_checkpoint_every_1000_steps_in_training_only() -> None:
    from lightning.pytorch.callbacks import ModelCheckpoint

    from dmm_align.config import compose
    from dmm_align.tasks import _callbacks

    cfg = compose("train", ["callbacks=milestones", "paths.run_dir=/tmp/run-x", "logger=none"])
    assert cfg.callbacks.milestones.every_n_train_steps == 1000 and "metrics" in cfg.callbacks
    assert rr_vs_steps.MILESTONE.search(cfg.callbacks.milestones.filename.format(step=2000) + ".ckpt").group(1) == "2000"
    kept = [c for c in _callbacks(cfg, training=True) if isinstance(c, ModelCheckpoint)]
    assert sorted(str(c.dirpath) for c in kept) == ["/tmp/run-x/checkpoints", "/tmp/run-x/milestones"]
    assert not any(isinstance(c, ModelCheckpoint) for c in _callbacks(cfg, training=False))


def test_evaluations_run_at_most_at_once_and_report_the_failed(tmp_path: Path, monkeypatch) -> None:
    from dmm_align.cli import evaluations

    # a stand-in for dmm-align eval: records when it ran, fails on "fail"
    script = ("import sys, time; start = time.time(); time.sleep(0.5); "
              "print(start, time.time()); sys.exit(1 if sys.argv[-1] == 'fail' else 0)")
    monkeypatch.setattr(evaluations, "child_command",
                        lambda task, overrides: [sys.executable, "-c", script, *overrides])
    jobs = {tmp_path / name: [name] for name in ("a", "b", "fail")}
    assert evaluations.run_evaluations(jobs, at_once=2) == [tmp_path / "fail"]
    spans = {name: [float(v) for v in (tmp_path / name / evaluations.EVAL_LOG).read_text().split()]
             for name in ("a", "b", "fail")}
    assert spans["fail"][0] >= min(spans["a"][1], spans["b"][1])  # the third started when one of two ended
