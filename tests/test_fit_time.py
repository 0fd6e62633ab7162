"""``benchmarks/fit_time.py``: the training command of each variant and the table it writes."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dmm_align.config import compose
from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import fit_time  # noqa: E402


def test_the_loader_variant_differs_from_the_default_by_the_loader_only(tmp_path: Path) -> None:
    base = fit_time.train_command("strict_ds", "in_step", 300, "bench_synthetic_seen_hour", tmp_path, ["seed=1"])
    loader = fit_time.train_command("strict_ds", "loader", 300, "bench_synthetic_seen_hour", tmp_path, ["seed=1"])
    assert set(loader) - set(base) == {"data.num_workers=1", "data.pyramid_in_loader=true"}
    overrides = loader[loader.index("train") + 1:-1]
    cfg = compose("train", [*overrides, "paths.run_dir=/tmp/unused"])
    assert cfg.trainer.max_steps == 300 and cfg.data.pyramid_in_loader and cfg.data.num_workers == 1
    assert cfg.test_after_fit is False and cfg.trainer.limit_val_batches == 0 and cfg.seed == 1


def test_the_table_has_a_row_per_record_with_its_projection() -> None:
    record = {"preset": "strict_ds", "variant": "loader", "steps": 300, "fit_s": 120.0, "s_per_step": 0.4,
              "projected_3000_min": 20.0, "git_commit": "abc1234", "machine": "a CPU", "command": "python ...",
              "experiment": "bench_redkitchen_hour", "overrides": ["data=redkitchen", "data.raw_root=/data/rk"]}
    tested = {**record, "preset": "matr_baseline", "test": {"IR": 0.1234, "FMR": 0.5, "RR": 0.25, "PIR": 0.6},
              "test_pairs": 96, "matmul_gflops": [151.2, 98.7]}
    text = fit_time.markdown([record, tested])
    assert ("| strict_ds | `bench_redkitchen_hour` `data=redkitchen` | loader | 300 | 120 | 400 | 20.0 | - | - | abc1234 | a CPU |"
            in text and "`python ...`" in text)
    assert ("| matr_baseline | `bench_redkitchen_hour` `data=redkitchen` | loader | 300 | 120 | 400 | 20.0 | 12.3 / 25.0 (96) "
            "| 151 / 99 | abc1234 |") in text


def test_machine_speed_is_a_positive_rate() -> None:
    rate = fit_time.machine_speed(1)
    assert 1e8 < rate < 1e14


def test_run_folders_are_named_by_their_overrides() -> None:
    assert fit_time.run_name("strict_ds", "in_step", 300, []) == "strict_ds-in_step-300"
    named = fit_time.run_name("strict_ds", "in_step", 3000, ["seed=1", "model.x=a/b", "data.raw_root=/data/rk"])
    assert named == "strict_ds-in_step-3000-seed_1-model.x_a_b"


def test_tables_only_rewrites_the_table_from_the_records(tmp_path) -> None:
    record = {"preset": "matr_baseline", "variant": "in_step", "steps": 200, "fit_s": 100.0, "s_per_step": 0.5,
              "projected_3000_min": 25.0, "git_commit": "abc1234", "machine": "a CPU", "command": "python ...",
              "experiment": "bench_redkitchen_dense_hour", "overrides": []}
    (tmp_path / "fit_time.json").write_text(json.dumps([record]))
    assert fit_time.main(["--tables-only", "--out", str(tmp_path / "fit_time")]) == 0
    assert "| matr_baseline | `bench_redkitchen_dense_hour` | in_step | 200 |" in (tmp_path / "fit_time.md").read_text()
