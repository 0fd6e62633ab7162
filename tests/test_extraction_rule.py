"""benchmarks/extraction_rule.py: rule names, caps and the summary of its records."""

from __future__ import annotations

import argparse
import sys

import pytest

from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import extraction_rule  # noqa: E402


def test_rule_names_and_caps() -> None:
    assert extraction_rule.rule_name(300, False) == "top300"
    assert extraction_rule.rule_name(None, True) == "all+mutual"
    assert extraction_rule.rule_override(100, True) == {"extraction": {"max_correspondences": 100, "mutual": True}}
    assert extraction_rule.parse_cap("all") is None and extraction_rule.parse_cap("300") == 300
    with pytest.raises(argparse.ArgumentTypeError, match="positive count"):
        extraction_rule.parse_cap("0")


def _record(seed: int, rr: dict[str, list[float]]) -> dict:
    rules = {name: {"pairs": [{"IR": 0.1, "count": 100, "RR": value} for value in values]} for name, values in rr.items()}
    return {"dataset": "synthetic", "preset": "strict_ds", "split": "val", "seed": seed, "own_rule": "top100",
            "rules": rules}


def test_summary_pools_seeds_and_differences_rules_to_the_own_rule() -> None:
    records = [_record(0, {"top100": [0, 0, 1, 0], "top300": [1, 1, 1, 0]}),
               _record(1, {"top100": [0, 0, 0, 0], "top300": [1, 0, 1, 0]})]
    rows = {row["rule"]: row for row in extraction_rule.summarize(records)}
    assert rows["top100"]["RR_diff"] is None and rows["top100"]["reference"] == "top100"
    assert rows["top300"]["RR"] == pytest.approx(5 / 8) and rows["top300"]["pairs"] == 8
    assert rows["top300"]["seeds"] == [0, 1]
    diff = rows["top300"]["RR_diff"]
    assert diff["delta"] == pytest.approx(0.5)  # seed 0: 0.75 - 0.25, seed 1: 0.5 - 0
    assert diff["low"] <= diff["delta"] <= diff["high"]
    assert rows["top300"]["FMR"] == 1.0  # every pair's IR (0.1) reaches the protocol's 10 %
