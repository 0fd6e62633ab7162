"""`dmm-align demo` (the main job of `make demo`) and the README block `benchmarks/demo.py` writes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dmm_align.cli.demo import demo_rows
from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import demo as demo_benchmark  # noqa: E402


def test_demo_rows_put_the_model_beside_chance() -> None:
    model = {"IR": 0.2, "FMR": 0.75, "RR": 0.3, "PIR": 0.5}
    assert demo_rows(model, {"IR": 0.02, "FMR": 0.0, "RR": 0.05, "PIR": 0.5}) == [
        ["model", "20.0", "75.0", "30.0", "50.0", "6.0x"],
        ["chance", "2.0", "0.0", "5.0", "50.0", ""],
    ]
    # chance registering nothing leaves the ratio undefined, not infinite
    assert demo_rows(model, {"IR": 0.0, "FMR": 0.0, "RR": 0.0, "PIR": None})[0][-1] == "-"


def _record(seed: int, commit: str, commit_time: int, rr: float) -> dict:
    side = {"num_pairs": 64, "IR": 0.1, "FMR": 0.5, "PIR": 0.4}
    return {"seed": seed, "threads": 2, "wall_s": 480.0, "model": {**side, "RR": rr},
            "chance": {**side, "RR": 0.0}, "git_commit": commit, "git_commit_time": commit_time,
            "machine": "Some CPU, 2 cores, torch 2.13.0+cpu, 1 torch threads"}


def test_readme_block_shows_the_newest_commits_records_only(tmp_path: Path) -> None:
    records = [_record(0, "aaaaaaa", 1, 0.5), _record(0, "bbbbbbb", 2, 0.25), _record(1, "bbbbbbb", 2, 0.125)]
    block = demo_benchmark.readme_block(records)
    assert "bbbbbbb" in block and "aaaaaaa" not in block
    assert "| 0 | 10.0 | 50.0 | 25.0 | 40.0 | - | 64 | 8.0 | bbbbbbb |" in block
    assert "| 1 | 10.0 | 50.0 | 12.5 | 40.0 | - | 64 | 8.0 | bbbbbbb |" in block
    assert "the demo at 2 torch threads" in block and "1 torch threads" not in block
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{demo_benchmark.BEGIN}\nold\n{demo_benchmark.END}\noutro\n")
    demo_benchmark.rewrite_readme(readme, block)
    assert readme.read_text() == f"intro\n{block}\noutro\n"
    readme.write_text("no block\n")
    with pytest.raises(SystemExit, match="needs one"):
        demo_benchmark.rewrite_readme(readme, block)


def test_the_readme_has_the_demo_block() -> None:
    text = (REPO_ROOT / "README.md").read_text()
    assert text.count(demo_benchmark.BEGIN) == 1 and text.count(demo_benchmark.END) == 1


@pytest.mark.slow
def test_demo_trains_tests_and_tests_chance_on_the_same_pairs(tmp_path: Path) -> None:
    run_dir = tmp_path / "demo"
    command = [sys.executable, "-m", "dmm_align.cli.main", "demo", "--run-dir", str(run_dir),
               "--experiment", "smoke_train", "model=matr_baseline", "scale=cpu", "trainer.max_steps=2",
               "data.max_pairs.val=1", "data.max_pairs.test=3", "test_ransac_iterations=200", "logger=none",
               "trainer.enable_progress_bar=false", "data.progress=false"]
    done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    record = json.loads((run_dir / "demo.json").read_text())
    assert record["model"]["num_pairs"] == record["chance"]["num_pairs"] == 3
    chance_pairs = [json.loads(line)["pair_id"] for line in (run_dir / "chance" / "pairs.jsonl").read_text().splitlines()]
    model_pairs = [json.loads(line)["pair_id"] for line in (run_dir / "test" / "pairs.jsonl").read_text().splitlines()]
    assert chance_pairs == model_pairs
    assert "RR / chance" in done.stdout and "chance" in done.stdout.splitlines()[-2]
    assert record["fit_s"] > 0 and record["test_and_chance_s"] > 0
    # a finished folder is neither trained nor tested again
    again = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stderr[-4000:]
    assert "side by side" not in again.stdout and json.loads((run_dir / "demo.json").read_text())["train_s"] < 30


def test_fit_seconds_sums_the_attempts_and_leaves_the_test_out(tmp_path: Path) -> None:
    from dmm_align.tasks import TIMING_FILE, _record_fit_time, _record_test_time, fit_seconds

    assert fit_seconds(tmp_path) is None
    _record_fit_time(tmp_path, 100.04, 400)  # killed at step 400, then resumed to the budget
    _record_fit_time(tmp_path, 50.0, 1000)
    _record_test_time(tmp_path, 30.0)
    timing = json.loads((tmp_path / TIMING_FILE).read_text())
    assert timing == {"fit": [{"seconds": 100.0, "end_step": 400}, {"seconds": 50.0, "end_step": 1000}],
                      "test_seconds": 30.0}
    assert fit_seconds(tmp_path) == 150.0
