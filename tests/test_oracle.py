"""The platform's self-check: the oracle matcher through the full evaluation path on the synthetic
benchmark (and chance, which must fail)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import run_task

pytestmark = pytest.mark.slow

PAIRS = ["data.max_pairs.test=16"]


def test_oracle_registers_every_pair(tmp_path: Path) -> None:
    summary = run_task("eval", ["model=oracle", *PAIRS], tmp_path)
    assert summary["overall"]["RR"] == 1.0
    assert summary["overall"]["IR"] >= 0.95
    assert summary["num_failed"] == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["schema"] == 2 and metrics["pairs"] == "pairs.jsonl" and metrics["split"] == "test" and metrics["pose_source"] == "ransac"
    assert metrics["num_pairs"] == 16
    assert metrics["overall"]["PIR"] is None
    assert set(metrics["overall"]) == {"IR", "FMR", "RR", "PIR", "RRE_deg", "RTE_m"}
    assert all(scene["num_pairs"] > 0 for scene in metrics["per_scene"].values())
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "metrics.md").is_file()


@pytest.mark.parametrize("outlier_fraction", [0.25, 0.5])
def test_oracle_with_outliers(tmp_path: Path, outlier_fraction: float) -> None:
    summary = run_task(
        "eval", ["model=oracle", f"model.extraction.outlier_fraction={outlier_fraction}", *PAIRS], tmp_path
    )
    assert abs(summary["overall"]["IR"] - (1 - outlier_fraction)) <= 0.05
    assert summary["overall"]["RR"] >= 0.9


def test_oracle_with_pixel_noise_stays_registered(tmp_path: Path) -> None:
    summary = run_task("eval", ["model=oracle", "model.extraction.pixel_noise=2.0", *PAIRS], tmp_path)
    assert summary["overall"]["RR"] >= 0.9


def test_random_matcher_fails(tmp_path: Path) -> None:
    summary = run_task("eval", ["model=random", "test_ransac_iterations=5000", *PAIRS], tmp_path)
    assert summary["overall"]["RR"] <= 0.1
    assert summary["overall"]["IR"] <= 0.1


def test_training_the_oracle_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no trainable parameters"):
        run_task("train", ["model=oracle"], tmp_path)
