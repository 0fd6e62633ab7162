"""The benchmark scripts' tables and records (train_matchers.py, loss_balance.py), on hand-built records."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from dmm_align.paths import REPO_ROOT


def _benchmark_script(name: str) -> ModuleType:
    """Imports ``benchmarks/<name>.py`` as the scripts run it: their folder on ``sys.path``."""
    path = REPO_ROOT / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    sys.path.insert(0, str(path.parent))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path.parent))
    return module


@pytest.fixture(scope="module")
def train_matchers() -> ModuleType:
    return _benchmark_script("train_matchers")


def _record(preset: str, seed: int, split: str, ir: float, fmr: float) -> dict[str, Any]:
    return {
        "dataset": "redkitchen", "split": split, "preset": preset, "seed": seed, "budget": "bench_x",
        "steps": 3000, "wall_s": 100.0 + seed, "machine": "test machine", "git_commit": "abc1234",
        "run_dir": f"benchmarks/runs/redkitchen/bench_x/{preset}-s{seed}",
        "command": f"train data=redkitchen model={preset} seed={seed} experiment=bench_x "
                   f"hydra.run.dir=benchmarks/runs/redkitchen/bench_x/{preset}-s{seed}",
        "IR": ir, "FMR": fmr, "RR": 0.0, "PIR": 0.5, "num_pairs": 32, "per_scene": {},
    }


def _records(split: str = "test") -> list[dict[str, Any]]:
    """matr_baseline above 3x both chances on both seeds; strict_ds above on seed 0 only; chance."""
    rows = [
        ("matr_baseline", 0, 0.12, 0.60), ("matr_baseline", 1, 0.14, 0.50),
        ("strict_ds", 0, 0.13, 0.40), ("strict_ds", 1, 0.05, 0.30),
        ("chance", 0, 0.035, 0.03), ("chance", 1, 0.03, 0.0),
        ("matr_baseline+fine_chance", 0, 0.03, 0.0), ("matr_baseline+fine_chance", 1, 0.04, 0.0),
        ("strict_ds+fine_chance", 0, 0.02, 0.0), ("strict_ds+fine_chance", 1, 0.03, 0.0),
    ]
    return [_record(p, s, split, ir, fmr) for p, s, ir, fmr in rows]


def _table_rows(text: str, split: str) -> dict[str, list[str]]:
    """The cells of each preset row of a split's table."""
    block = text.split(f"**{split}**", 1)[1].split("**", 1)[0]
    rows = {}
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 1 and cells[0] and not cells[0].startswith("---") and cells[0] != "preset":
            rows[cells[0]] = cells[1:]
    return rows


def test_table_cells_and_verdicts(train_matchers: ModuleType) -> None:
    text = train_matchers.tables(_records("val") + _records("test"))
    assert "### redkitchen, budget `bench_x` (3000 steps)" in text
    rows = _table_rows(text, "test")
    assert set(rows) == {"matr_baseline", "strict_ds", "chance"}
    ir, fmr, _, _, wall, verdict, fine_chance, fine_verdict = rows["matr_baseline"]
    assert ir == "13.0 (12.0 / 14.0)" and fmr == "55.0 (60.0 / 50.0)" and wall == "100 (100 / 101)"
    assert verdict == "yes" and fine_verdict == "yes"
    assert fine_chance == "3.5 (3.0 / 4.0) / 0.0 (0.0 / 0.0)"
    # seed 1 of strict_ds: 5 % IR is below 3x chance's 3 % and 3x its fine chance's 3 %
    assert rows["strict_ds"][5] == "no" and rows["strict_ds"][7] == "no"
    assert rows["chance"][5] == "-" and rows["chance"][6] == "-"


def test_the_header_names_every_machine_a_table_ran_on(train_matchers: ModuleType) -> None:
    records = _records("val") + _records("test")
    assert "Machine: test machine." in train_matchers.tables(records)
    records = [{**r, "machine": "other machine"} if r["seed"] == 1 and r["preset"] == "chance" else r for r in records]
    assert "Machines: other machine (1 run); test machine (9 runs)." in train_matchers.tables(records)


def test_verdict_needs_every_seeds_baseline(train_matchers: ModuleType) -> None:
    records = [r for r in _records() if not (r["preset"] == "chance" and r["seed"] == 1)]
    records = [r for r in records if not (r["preset"] == "strict_ds" and r["seed"] == 1)]
    rows = _table_rows(train_matchers.tables(records), "test")
    assert rows["matr_baseline"][5] == "-"  # chance of seed 1 missing
    assert rows["matr_baseline"][7] == "yes"
    # a seed only some presets have shows as '-' in the others' cells
    assert rows["strict_ds"][0] == "13.0 (13.0 / -)" and rows["strict_ds"][4] == "100 (100 / -)"
    assert rows["strict_ds"][7] == "yes"


def test_store_replaces_records_with_the_same_key(train_matchers: ModuleType, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(train_matchers, "RECORDS", tmp_path / "train_records.json")
    train_matchers._store(_records())
    newer = _record("strict_ds+fine_chance", 1, "test", 0.05, 0.0)
    train_matchers._store([newer])
    stored = train_matchers.load_records()
    assert len(stored) == len(_records())
    assert [r["IR"] for r in stored if r["preset"] == "strict_ds+fine_chance" and r["seed"] == 1] == [0.05]


def test_a_retrained_run_drops_its_stale_fine_chance_record(
    train_matchers: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(train_matchers, "RECORDS", tmp_path / "train_records.json")
    old_fine_chance = [_record("strict_ds+fine_chance", 0, "test", 0.03, 0.0)]
    other = [_record("strict_ds+fine_chance", 1, "test", 0.03, 0.0)]
    train_matchers._store([_record("strict_ds", 0, "test", 0.1, 0.5)] + old_fine_chance + other)
    train_matchers._store([_record("strict_ds", 0, "test", 0.2, 0.6)])
    kept = {(r["preset"], r["seed"]): r["IR"] for r in train_matchers.load_records()}
    assert kept == {("strict_ds", 0): 0.2, ("strict_ds+fine_chance", 1): 0.03}


def test_train_matchers_jobs_are_sweep_jobs_of_model_presets_in_its_run_folders(
    train_matchers: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dmm_align import sweep

    monkeypatch.setattr(train_matchers, "RUNS_ROOT", tmp_path / "runs")
    jobs = train_matchers.plan_runs("synthetic", "smoke_train", [("strict_ds", 0), ("chance", 0), ("strict_ds", 1)],
                                    ["trainer.max_steps=3"])
    assert all(isinstance(job, sweep.SweepJob) and job.group == "model" for job in jobs)
    assert [(job.row, job.seed) for job in jobs] == [("strict_ds", 0), ("chance", 0), ("strict_ds", 1)]
    for job in jobs:
        assert job.run_dir == train_matchers.training_run_dir("synthetic", "smoke_train", job.row, job.seed,
                                                              tmp_path / "runs")
        assert job.overrides == (
            "data=synthetic", "experiment=smoke_train", "logger=csv", "trainer.enable_progress_bar=false",
            "data.progress=false", "trainer.max_steps=3", f"model={job.row}", f"seed={job.seed}",
            f"hydra.run.dir={job.run_dir}")
        # the exact process: `dmm-align train` with these overrides (the display switches are there already)
        command = sweep.train_command(job)
        assert command[command.index("train") + 1:] == list(job.overrides)
    assert jobs[0].run_dir == tmp_path / "runs" / "synthetic" / "smoke_train" / "strict_ds-s0"
    assert train_matchers.sweep_dir_of("synthetic", "smoke_train") == tmp_path / "runs" / "synthetic" / "smoke_train"
    config = sweep.job_config(jobs[0])
    assert config["model"]["name"] == "strict_ds" and config["trainer"]["max_steps"] == 3 and config["seed"] == 0
    for override in ("seed=3", "model=chance", "hydra.run.dir=x"):
        with pytest.raises(sweep.SweepError, match="sets .* per job"):
            train_matchers.plan_runs("synthetic", "smoke_train", [("strict_ds", 0)], [override])


_METRICS = {"schema": 1, "split": "test", "pose_source": "ransac", "thresholds": {}, "per_scene": {},
            "overall": {"IR": 0.5, "FMR": 0.25, "RR": 0.75, "PIR": 0.125}, "num_pairs": 3, "num_failed": 0}


def test_train_matchers_trains_through_the_sweep_and_a_second_call_skips_what_finished(
    train_matchers: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """main() end to end, each training a stand-in process that writes a finished run's files: the sweep
    launches it (basic launcher), the records are made from the run folder and its sweep_job.json; a second
    call trains nothing; a finished run left unrecorded is recorded without training; an unrecorded run folder
    from before the sweep (no sweep_job.json) is moved aside and trained anew; a recorded one is left alone."""
    from dmm_align import sweep

    for name in ("RECORDS", "README", "RUNS_ROOT"):  # main() moves them under --out; restored afterwards
        monkeypatch.setattr(train_matchers, name, getattr(train_matchers, name))
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps(_METRICS))

    def stand_in(job: Any) -> list[str]:
        script = (
            "import pathlib, shutil, sys\n"
            f"run = pathlib.Path({str(job.run_dir)!r})\n"
            "(run / 'config.yaml').write_text('trainer:\\n  max_steps: 7\\n')\n"
            f"for name in ('metrics.json', 'metrics_val.json'): shutil.copy({str(metrics)!r}, run / name)\n"
            "print('trained', *sys.argv[1:])\n"
        )
        return [sys.executable, "-c", script, "train", *job.overrides]

    monkeypatch.setattr(sweep, "train_command", stand_in)
    out = tmp_path / "out"
    argv = ["--dataset", "synthetic", "--budget", "smoke_train", "--presets", "strict_ds", "chance", "--seeds", "0",
            "--jobs", "1", "--no-fine-chance", "--out", str(out), "--allow-dirty"]
    budget_dir = out / "runs" / "synthetic" / "smoke_train"
    strict, chance = budget_dir / "strict_ds-s0", budget_dir / "chance-s0"

    def records() -> list[dict[str, Any]]:
        return json.loads((out / "train_records.json").read_text())

    def launches(run_dir: Path) -> int:
        return (run_dir / "sweep.log").read_text().count("trained train data=synthetic")

    assert train_matchers.main(argv) == 0
    first = records()
    assert sorted((r["preset"], r["split"]) for r in first) == [
        ("chance", "test"), ("chance", "val"), ("strict_ds", "test"), ("strict_ds", "val")]
    job_record = json.loads((strict / "sweep_job.json").read_text())
    test = next(r for r in first if (r["preset"], r["split"]) == ("strict_ds", "test"))
    assert test["run_dir"] == str(strict) and test["steps"] == 7 and test["IR"] == 0.5 and test["num_pairs"] == 3
    assert test["command"] == "train " + " ".join(job_record["overrides"])
    assert test["command"].startswith("train data=synthetic experiment=smoke_train logger=csv ")
    assert test["wall_s"] == job_record["total_wall_s"] and len(job_record["attempts"]) == 1
    assert test["git_commit"] == train_matchers.git_commit()
    status = json.loads((budget_dir / "sweep_status.json").read_text())
    assert status["script"] == "benchmarks/train_matchers.py" and status["launcher"] == "basic"
    assert [(j["row"], j["status"]) for j in status["jobs"]] == [("strict_ds", "done"), ("chance", "done")]
    assert "| strict_ds |" in (out / "README.md").read_text()
    assert launches(strict) == launches(chance) == 1

    # again: every run is recorded, none is planned
    capsys.readouterr()
    assert train_matchers.main(argv) == 0
    assert "0 run(s) to do" in capsys.readouterr().out
    assert records() == first and json.loads((budget_dir / "sweep_status.json").read_text()) == status

    # the records lost (a script killed after its runs finished): the sweep skips the finished runs, the
    # script records them from their folders
    (out / "train_records.json").unlink()
    assert train_matchers.main(argv) == 0
    assert launches(strict) == launches(chance) == 1
    assert [j["before"] for j in json.loads((budget_dir / "sweep_status.json").read_text())["jobs"]] == [
        "finished", "finished"]
    assert sorted(records(), key=train_matchers._key) == sorted(first, key=train_matchers._key)

    # a recorded run folder without sweep_job.json (trained before the script used the sweep): left alone
    (chance / "sweep_job.json").unlink()
    assert train_matchers.main(argv) == 0
    assert chance.is_dir() and not list(budget_dir.glob("chance-s0.stale-*"))

    # the same folder not recorded: said, moved aside (kept) and trained anew
    (out / "train_records.json").write_text(json.dumps([r for r in first if r["preset"] != "chance"]))
    capsys.readouterr()
    assert train_matchers.main(argv) == 0
    said = capsys.readouterr().out
    assert f"{chance} has no sweep_job.json" in said and "moved aside to chance-s0.stale-" in said
    (moved,) = budget_dir.glob("chance-s0.stale-*")
    assert (moved / "metrics.json").is_file() and launches(moved) == 1
    assert launches(chance) == 1 and (chance / "sweep_job.json").is_file()
    assert len(records()) == 4 and launches(strict) == 1


def test_the_fine_chance_of_a_trained_run_is_recorded_from_its_evaluations(
    train_matchers: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """fine_chance_one with a stand-in for `dmm-align eval`: one process per split (run as the sweep runs
    its processes), each logged to benchmark.log, recorded as <preset>+fine_chance; no checkpoint, no record."""
    monkeypatch.setattr(train_matchers, "RUNS_ROOT", tmp_path / "runs")
    monkeypatch.setattr(train_matchers, "_launch_commit", lambda allow_dirty, what: "abc1234")
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps(_METRICS))

    def stand_in(dataset: str, budget: str, preset: str, seed: int, split: str, checkpoint: Path,
                 out_dir: Path) -> list[str]:
        name = "metrics.json" if split == "test" else "metrics_val.json"
        script = (f"import os, pathlib, shutil; pathlib.Path({str(out_dir)!r}).mkdir(parents=True, exist_ok=True); "
                  f"shutil.copy({str(metrics)!r}, pathlib.Path({str(out_dir)!r}, {name!r})); "
                  "print('threads', os.environ['OMP_NUM_THREADS'], os.environ['WANDB_MODE'])")
        return [sys.executable, "-c", script, "eval", f"split={split}", f"model={preset}"]

    monkeypatch.setattr(train_matchers, "fine_chance_command", stand_in)
    run_dir = train_matchers.training_run_dir("synthetic", "b", "strict_ds", 0, tmp_path / "runs")
    assert train_matchers.fine_chance_one("synthetic", "b", "strict_ds", 0, 7, threads=2) == []  # no checkpoint
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "last.ckpt").write_bytes(b"weights")
    val, test = train_matchers.fine_chance_one("synthetic", "b", "strict_ds", 0, 7, threads=2)
    assert (val["split"], test["split"]) == ("val", "test") and test["preset"] == "strict_ds+fine_chance"
    assert test["command"] == "eval split=test model=strict_ds" and test["steps"] == 7 and test["IR"] == 0.5
    assert test["git_commit"] == "abc1234" and test["run_dir"] == str(run_dir / "fine_chance" / "test")
    assert "threads 2 offline" in (run_dir / "fine_chance" / "test" / "benchmark.log").read_text()


def test_a_commit_is_dirty_for_changed_code_but_not_for_changed_records(train_matchers, tmp_path: Path) -> None:
    import subprocess

    def git(*args: str) -> None:
        subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=tmp_path, check=True,
                       capture_output=True)

    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    records, code = tmp_path / "benchmarks" / "results" / "train_records.json", tmp_path / "train.py"
    records.write_text("[]")
    code.write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "init")
    clean = train_matchers.git_commit(tmp_path)
    records.write_text("[{}]")
    assert train_matchers.git_commit(tmp_path) == clean
    code.write_text("x = 2\n")
    assert train_matchers.git_commit(tmp_path) == clean + "-dirty"


def test_loss_balance_names_initialization_and_trained_records_apart(tmp_path: Path) -> None:
    module = _benchmark_script("loss_balance")
    common = {"dataset": "redkitchen", "budget": "b", "batches": 3, "machine": "m", "git_commit": "abc1234"}
    records = [
        {**common, "norms": {"strict_ds": {"coarse": 2.0, "fine": 0.3}}},
        {**common, "norms": {"strict_ds": {"coarse": 0.4, "fine": 1.9}}, "trained_seed": 1},
    ]
    module.write_markdown(records, tmp_path / "loss_balance.md")
    text = (tmp_path / "loss_balance.md").read_text()
    assert "## redkitchen, budget `b`, at initialization" in text
    assert "## redkitchen, budget `b`, trained, seed 1" in text
    assert "--batches 3 --trained-seed 1`" in text
    assert "| strict_ds | 0.4 | 1.9 |" in text
    with pytest.raises(SystemExit, match="no checkpoint .*partial_ds-s7"):
        module.trained_checkpoint("redkitchen", "no_such_budget", "partial_ds", 7)


def test_loss_jumps_finds_a_rise_above_the_running_minimum() -> None:
    module = _benchmark_script("loss_jumps")
    falling = [(step, 1.0 - step / 1000) for step in range(0, 600, 20)]
    assert module.largest_rise(falling, 100) == (0.0, 0)
    jumped = [(step, 1.0 - step / 1000 if step < 300 else 0.9) for step in range(0, 600, 20)]
    rise, step = module.largest_rise(jumped, 100)
    # the lowest window mean is the one ending at step 280 (0.76); the highest after it is 0.9 from step 380
    assert rise == pytest.approx(0.9 - 0.76) and step == 380
    assert module.largest_rise(falling[:3], 100) is None


def test_loss_jumps_stitches_the_attempts_of_a_resumed_run(tmp_path: Path) -> None:
    module = _benchmark_script("loss_jumps")
    attempts = {
        0: [(19, 0.9), (39, 0.8), (59, 0.7)],  # killed after step 59, last checkpoint at step 40
        1: [(39, 0.75), (59, 0.65), (79, 0.6)],
    }
    for version, rows in attempts.items():
        folder = tmp_path / "csv" / f"version_{version}"
        folder.mkdir(parents=True)
        lines = ["epoch,step,train/coarse,val/IR"] + [f"0,{step},{value}," for step, value in rows]
        (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert module.read_train_curve(tmp_path, "coarse") == [(19, 0.9), (39, 0.75), (59, 0.65), (79, 0.6)]
    assert module.read_train_curve(tmp_path, "fine") == []
    with pytest.raises(SystemExit, match="no CSV log"):
        module.read_train_curve(tmp_path / "missing", "coarse")


def test_refinement_effect_matched_count_and_paired_interval() -> None:
    import numpy as np
    import torch

    from dmm_align.types import Correspondences

    module = _benchmark_script("refinement_effect")
    corr = Correspondences(torch.zeros(4, 2), torch.arange(12.0).view(4, 3), torch.tensor([0.1, 0.9, 0.5, 0.7]),
                           torch.zeros(4, dtype=torch.long))
    top = module.top_weighted(corr, 2)
    assert top.weights.tolist() == pytest.approx([0.9, 0.7]) and top.points[:, 0].tolist() == [3.0, 9.0]
    assert len(module.top_weighted(corr, 9)) == 4
    names = [v.name for v in module.grid_variants(["300", "noise"], [1, 4])]
    assert names == ["t=300/1", "t=300/4", "noise/1", "noise/4"]
    assert module.grid_variants(["300"], [4])[0].override == {
        "loop": {"iterations": 4}, "refinement": {"num_steps": 4, "start_step": 300, "from_noise": False}}
    # two checkpoints; side b is a + 0.1 on every defined pair; the NaN pair is left out of both sides
    a = np.array([0.2, 0.4, np.nan, 0.0])
    same = module.paired_difference([(a, a + 0.1), (a, a + 0.1)], resamples=200)
    assert same["delta"] == pytest.approx(0.1) and same["low"] == pytest.approx(0.1) and same["high"] == pytest.approx(0.1)
    assert same["a"] == pytest.approx(0.2)
    noisy = module.paired_difference([(np.zeros(50), np.random.default_rng(0).normal(0, 1, 50))], resamples=500)
    assert noisy["low"] < noisy["delta"] < noisy["high"]
    assert module.paired_difference([(np.array([np.nan]), np.array([1.0]))])["delta"] is None


def _closed_loop_run(folder: Path, registered: list[bool], losses: list[tuple[float, float]], commit: str) -> None:
    """A finished sweep run: metrics.json (schema 2), pairs.jsonl, a CSV log and sweep_job.json."""
    folder.mkdir(parents=True)
    pairs = [{"pair_id": f"k/{i}", "scene": "k", "seed": 0, "step": 1, "IR": 0.1, "PIR": 0.5, "correspondences": 10,
              "patch_pairs": 5, "RMSE": 0.1, "RRE_deg": 1.0, "RTE_m": 0.1, "registered": r, "pose_source": "ransac"} for i, r in enumerate(registered)]
    (folder / "pairs.jsonl").write_text("".join(json.dumps(p) + "\n" for p in pairs))
    rr = sum(registered) / len(registered)
    (folder / "metrics.json").write_text(json.dumps({
        "schema": 2, "split": "test", "pose_source": "ransac", "pairs": "pairs.jsonl", "num_pairs": len(pairs),
        "num_failed": 0, "thresholds": {"inlier_m": 0.05, "fmr_ratio": 0.1, "rmse_m": 0.1},
        "overall": {"IR": 0.1, "FMR": 1.0, "RR": rr, "PIR": 0.5}, "per_scene": {},
        "extra_poses": {"dpnp": {"pose_source": "dpnp", "overall": {"RR": rr / 2}, "per_scene": {}}}}))
    (folder / "csv" / "version_0").mkdir(parents=True)
    lines = ["step,train/teacher,train/loss"] + [f"{20 * i},{t},{total}" for i, (t, total) in enumerate(losses)]
    (folder / "csv" / "version_0" / "metrics.csv").write_text("\n".join(lines) + "\n")
    (folder / "sweep_job.json").write_text(json.dumps({"commit": commit}))


def test_closed_loop_rows_compare_with_the_full_model(tmp_path: Path) -> None:
    module = _benchmark_script("closed_loop")
    from dmm_align.tables import load_table_spec

    curve = [(4.0, 9.0), (3.0, 8.0), (2.0, 7.0), (1.0, 2.0), (1.0, 2.0), (1.0, 2.0)]
    for seed in (0, 1):
        _closed_loop_run(tmp_path / "full" / f"seed{seed}", [True, True, False, False], curve, "abcdef0123")
        _closed_loop_run(tmp_path / "t3_diffusion_only" / f"seed{seed}", [True, False, False, False], curve,
                         "abcdef0123")
    (tmp_path / "t3_coexistence" / "seed0").mkdir(parents=True)  # unfinished: no metrics.json
    result = module.table(load_table_spec(3), [tmp_path])
    rows = {row["ablation"]: row for row in result["rows"]}
    assert rows["full"]["RR"] == [0.5, 0.5] and rows["full"]["RR_dpnp"] == [0.25, 0.25]
    assert rows["full"]["git_commit"] == ["abcdef0"] and "vs_full" not in rows["full"]
    difference = rows["t3_diffusion_only"]["vs_full"]["RR"]
    assert difference["difference"] == pytest.approx(-0.25) and difference["num_pairs"] == 4
    assert rows["t3_coexistence"]["seeds"] == [] and "vs_full" not in rows["t3_coexistence"]
    teacher = rows["full"]["losses"]["0"]["train/teacher"]
    assert teacher["first"] == pytest.approx(3.0) and teacher["last"] == pytest.approx(1.0) and teacher["logged"] == 6
    text = module.markdown(result)
    assert "| Matrix diffusion only | `t3_diffusion_only` |" in text and "-25.0 [" in text and "3 -> 1" in text


def test_efficiency_report_puts_both_checkpoints_side_by_side() -> None:
    module = _benchmark_script("efficiency")

    def side(size: float, teacher: str, teacher_params: int) -> dict[str, Any]:
        return {"machine": "cpu", "pairs": 2, "threads": 1, "size_mib": size, "tensors": 3, "keys": ["cfg"],
                "teacher": teacher, "parameters": {"total": 10 + teacher_params, "coarse": 10,
                                                   "teacher": teacher_params, "hinge": 0},
                "memory": {"peak_rss_mib": 900.0}, "step_s": 1.5,
                "stage_ms": {"dmm.coarse": 80.0, "dmm.refine": 0.0, "dmm.teacher": 0.0}}

    record = {"checkpoint": "run/last.ckpt", "git_commit": "abc1234",
              "training": side(21.0, "BundleUncertaintyTeacher", 7), "exported": side(6.5, "NoTeacher", 0)}
    text = module.markdown([record])
    assert "| checkpoint file (MiB) | 21.0 | 6.5 |" in text
    assert "| parameters, teacher | 7 | 0 |" in text and "parameters, hinge" not in text  # empty stages left out
    assert "| stage coarse (ms, CPU) | 80.0 | 80.0 |" in text and "stage refine" not in text
    assert "| stage teacher (ms, CPU) | 0.0 | 0.0 |" in text  # kept: it shows the teacher never runs


def test_refinement_effect_compares_the_mutual_variants_with_each_other() -> None:
    module = _benchmark_script("refinement_effect")

    def variant(rr: list[float]) -> dict[str, Any]:
        return {"pairs": [{"RR": r, "IR": 0.1} for r in rr]}

    record = {"kind": "main", "dataset": "d", "preset": "p", "seed": 0, "num_pairs": 4,
              "variants": {"off": variant([0, 0, 0, 0]), "off_mutual": variant([0, 1, 0, 0]),
                           "on_mutual": variant([1, 1, 1, 0])}}
    (row,) = module.mutual_comparison([record, {**record, "variants": {"off": variant([0])}}])
    assert row["pairs"] == 4 and row["RR"]["delta"] == pytest.approx(0.5) and row["IR"]["delta"] == pytest.approx(0.0)
    assert "| d | p | 0 | 4 | 25.0 -> 75.0 (+50.0 [" in module._mutual_table([record])
