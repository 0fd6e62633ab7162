"""``benchmarks/rooms_curve.py``: which rooms each run trains and tests on, the overrides it trains with, and
the record it writes from finished runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import yaml

from dmm_align.metrics.report import PAIRS_FILE, write_pairs_jsonl
from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import rooms_curve  # noqa: E402


def test_every_run_tests_on_the_same_rooms_none_trained_on() -> None:
    small, large = rooms_curve.room_splits(4, 64, 8), rooms_curve.room_splits(64, 64, 8)
    assert small["train"] == [f"room_{i:03d}/seq-01" for i in range(4)] == large["train"][:4]
    assert small["test"] == large["test"] == [f"room_{i:03d}/seq-01" for i in range(65, 73)]
    assert small["val"] == large["val"] == ["room_064/seq-01"]
    assert not set(large["test"]) & set(large["train"])
    with pytest.raises(ValueError, match="rooms must be in"):
        rooms_curve.room_splits(65, 64, 8)


def test_the_train_overrides_compose_to_the_runs_splits_and_generator(tmp_path: Path) -> None:
    from hydra.utils import instantiate

    from dmm_align.config import compose
    from dmm_align.data.synthetic import SyntheticConfig, split_sequences

    overrides = rooms_curve.train_overrides("matr_baseline", 2, 3, 2, 50, 1, tmp_path / "run")
    cfg = compose("train", [o for o in overrides if not o.startswith("hydra.")])
    assert cfg.seed == 1 and cfg.trainer.max_steps == 50 and cfg.trainer.limit_val_batches == 0
    assert cfg.data.splits.train == ["room_000/seq-01", "room_001/seq-01"]
    assert list(cfg.data.splits.test) == ["room_004/seq-01", "room_005/seq-01"]
    assert cfg.data.max_pairs.test is None  # every test pair
    generator = SyntheticConfig.from_mapping(cfg.data.reader.generator)
    generated = split_sequences(generator)  # the generator's own split puts these rooms where the run does
    assert generated["val"] == list(cfg.data.splits.val) and generated["test"] == list(cfg.data.splits.test)
    datamodule = instantiate(cfg.data, _convert_="partial")
    assert datamodule.splits["train"] == ["room_000/seq-01", "room_001/seq-01"]


def _finished_run(folder: Path, registered: list[bool], top1: float, minutes: float) -> None:
    rows = [{"pair_id": f"room_065/p{i}", "scene": "room_065", "seed": 0, "step": 3000, "IR": 0.2, "PIR": 0.5,
             "correspondences": 100, "patch_pairs": 10, "RMSE": 0.01 if r else 0.5, "RRE_deg": 1.0, "RTE_m": 0.01,
             "registered": r, "pose_source": "ransac"} for i, r in enumerate(registered)]
    folder.mkdir(parents=True)
    write_pairs_jsonl(folder / PAIRS_FILE, rows)
    rr = sum(registered) / len(registered)
    document = {
        "schema": 2, "split": "test", "pose_source": "ransac", "correspondences": None,
        "thresholds": {"preset": "matr", "inlier_m": 0.05, "fmr_ratio": 0.1, "rmse_m": 0.1, "max_depth_m": 6.0,
                       "mask_invalid_depth": False},
        "overall": {"IR": 0.2, "FMR": 1.0, "RR": rr, "PIR": 0.5},
        "per_scene": {"room_065": {"IR": 0.2, "FMR": 1.0, "RR": rr, "PIR": 0.5, "num_pairs": len(rows)}},
        "num_pairs": len(rows), "num_failed": 0, "data": None, "pairs": PAIRS_FILE,
        "diagnostics": {"fine_top1": top1, "fine_top1_chance": 0.05},
    }
    (folder / "metrics.json").write_text(json.dumps(document))
    (folder / "config.yaml").write_text(yaml.safe_dump({"seed": 0, "model": {"name": "matr_baseline"},
                                                       "data": {"name": "synthetic"}}))
    (folder / "timing.json").write_text(json.dumps({"fit": [{"seconds": 60 * minutes, "end_step": 3000}]}))


def test_finished_runs_are_recorded_without_training(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runs = tmp_path / "runs"
    _finished_run(rooms_curve.run_folder(runs, "matr_baseline", 1, 0), [True, False, False, False], 0.1, 20.0)
    _finished_run(rooms_curve.run_folder(runs, "matr_baseline", 2, 0), [True, True, True, False], 0.3, 21.0)
    monkeypatch.setattr(rooms_curve, "run_children", lambda *args, **kwargs: pytest.fail("trained a finished run"))
    out = tmp_path / "record"
    assert rooms_curve.main(["--rooms", "1", "2", "--runs", str(runs), "--out", str(out), "--resamples", "200",
                             "--allow-dirty"]) == 0
    record = json.loads(out.with_suffix(".json").read_text())[-1]
    points = {p["rooms"]: p for p in record["points"]}
    assert points[1]["RR"]["mean"] == 0.25 and points[2]["RR"]["mean"] == 0.75
    assert points[2]["fine_top1"]["mean"] == 0.3 and points[2]["fine_top1_chance"]["mean"] == 0.05
    low, high = points[2]["RR"]["interval"]
    assert low <= 0.75 <= high and high - low > 0
    assert points[1]["train_min"] == [20.0]
    table = out.with_suffix(".md").read_text()
    assert "| 2 | 50.0 | 30.0 | 5.0 | 20.0 | 100.0 | 75.0 [" in table
