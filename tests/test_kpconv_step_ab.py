"""``benchmarks/kpconv_step_ab.py``: the paired ratio, its interval and the table it writes."""

from __future__ import annotations

import sys

import pytest

from dmm_align.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import kpconv_step_ab  # noqa: E402


def test_the_ratio_is_of_consecutive_steps_and_its_interval_holds_it() -> None:
    times = {"pytorch_ms": [100.0, 200.0, 300.0, 400.0], "fused_ms": [95.0, 190.0, 330.0, 380.0], "kpconv_layers": 11}
    record = kpconv_step_ab.summarize("matr_baseline", times, 2)
    # ratios 0.95, 0.95, 1.10, 0.95: pairs, not the two medians (192.5 / 250 would be 0.77)
    assert record["ratio_median"] == pytest.approx(0.95)
    low, high = record["ratio_interval"]
    assert 0.95 - 1e-9 <= record["ratio_median"] <= high and low == pytest.approx(0.95)
    assert record["pytorch_median_ms"] == 250.0 and record["fused_median_ms"] == 260.0 and record["pairs"] == 4


def test_the_table_has_a_row_per_record() -> None:
    times = {"pytorch_ms": [300.0, 310.0], "fused_ms": [285.0, 290.0], "kpconv_layers": 11}
    record = {**kpconv_step_ab.summarize("partial_ds", times, 2), "git_commit": "abc1234", "machine": "a CPU",
              "command": "python benchmarks/kpconv_step_ab.py --presets partial_ds --pairs 2 --threads 2"}
    text = kpconv_step_ab.markdown([record])
    assert "| partial_ds | 2 | 305 | 288 | 0.943 [0.935, 0.950] | abc1234 | a CPU |" in text
    assert "`python benchmarks/kpconv_step_ab.py --presets partial_ds --pairs 2 --threads 2`" in text


def test_too_few_pairs_are_refused() -> None:
    with pytest.raises(SystemExit):
        kpconv_step_ab.main(["--pairs", "1"])
