"""benchmarks/speedup_equality.py: the item-2 rule on two evaluations of one checkpoint."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from dmm_align.metrics.report import PAIR_KEYS
from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import speedup_equality  # noqa: E402


def _run(folder: Path, rows: list[dict]) -> Path:
    """A run folder holding only a pairs.jsonl (compare.load_run reads it without a metrics.json)."""
    folder.mkdir()
    lines = [json.dumps({key: row.get(key) for key in PAIR_KEYS}) for row in rows]
    (folder / "pairs.jsonl").write_text("\n".join(lines) + "\n")
    return folder


def _pairs(count: int, ir: float = 0.2, registered_until: int = 10) -> list[dict]:
    return [{"pair_id": f"p{i}", "scene": "room", "seed": 0, "step": 10, "IR": ir, "PIR": 0.5, "correspondences": 300,
             "patch_pairs": 40, "RMSE": 0.05, "RRE_deg": 1.0, "RTE_m": 0.05, "registered": i < registered_until,
             "pose_source": "ransac"} for i in range(count)]


def test_identical_runs_are_exact(tmp_path: Path) -> None:
    before, after = _run(tmp_path / "a", _pairs(20)), _run(tmp_path / "b", _pairs(20))
    result = speedup_equality.judge(before, after)
    assert result["verdict"] == "exact" and result["registration_flips"] == 0
    assert not any(result["differing_pairs"].values())


def test_a_small_ir_change_is_approximate_and_flips_are_counted(tmp_path: Path) -> None:
    after_rows = _pairs(98, ir=0.2001, registered_until=11)  # every IR moves a little, one pair flips
    result = speedup_equality.judge(_run(tmp_path / "a", _pairs(98)), _run(tmp_path / "b", after_rows))
    assert result["differing_pairs"]["IR"] == 98 and result["registration_flips"] == 1
    assert result["allowed_flips"] == 2 and result["verdict"] == "approximate"


def test_too_many_flips_fail_the_rule(tmp_path: Path) -> None:
    result = speedup_equality.judge(_run(tmp_path / "a", _pairs(98)),
                                    _run(tmp_path / "b", _pairs(98, registered_until=13)))
    assert result["registration_flips"] == 3 and result["verdict"] == "fails the rule"


def test_different_pairs_are_an_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="different pairs"):
        speedup_equality.judge(_run(tmp_path / "a", _pairs(5)), _run(tmp_path / "b", _pairs(6)))
