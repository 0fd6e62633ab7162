"""``dmm-align tables``: the table specs (``ablations/tables``) and the tables rendered from fake run folders
(``config.yaml`` + ``metrics.json`` + ``pairs.jsonl`` written by hand). Fast: no model runs."""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from dmm_align.cli.main import main
from dmm_align.metrics.report import PAIRS_FILE, write_metrics_json, write_pairs_jsonl
from dmm_align.tables import (
    MEAN,
    TablesError,
    ablation_presets,
    available_tables,
    bootstrap_interval,
    build_tables,
    find_runs,
    load_table_spec,
    load_table_specs,
    render_tables,
)

PAPER_TEX = Path("/work/shared/paper/dmm-align.tex")
FMR_RATIO = 0.1


# ----------------------------------------------------------------------------------------------------------
# fake runs


def _scene_mean(pairs: list[dict], value) -> float | None:
    scenes = sorted({p["scene"] for p in pairs})
    means = []
    for scene in scenes:
        values = [value(p) for p in pairs if p["scene"] == scene and value(p) is not None]
        if values:
            means.append(sum(values) / len(values))
    return sum(means) / len(means) if means else None


def _summary(pairs: list[dict]) -> dict:
    """metrics.json's summary of the pair rows, as the metrics callback computes it (means over scenes)."""
    def metrics(rows):
        return {"IR": _scene_mean(rows, lambda p: p["IR"]), "FMR": _scene_mean(rows, lambda p: float(p["IR"] >= FMR_RATIO)),
                "RR": _scene_mean(rows, lambda p: float(p["registered"])), "PIR": _scene_mean(rows, lambda p: p["PIR"]),
                "RRE_deg": None, "RTE_m": None}
    scenes = sorted({p["scene"] for p in pairs})
    per_scene = {s: {**metrics([p for p in pairs if p["scene"] == s]), "num_pairs": sum(p["scene"] == s for p in pairs)}
                 for s in scenes}
    return {"overall": metrics(pairs), "per_scene": per_scene, "num_pairs": len(pairs), "num_failed": 0,
            "pose_source": "ransac",
            "thresholds": {"preset": "matr", "inlier_m": 0.05, "fmr_ratio": FMR_RATIO, "rmse_m": 0.1,
                           "max_depth_m": 6.0, "mask_invalid_depth": False}}


def _config(folder: Path, row: str, seed: int, dataset: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.yaml").write_text(yaml.safe_dump({"task_name": "train", "seed": seed, "model": {"name": row},
                                                        "data": {"name": dataset}}))


def write_run(folder: Path, row: str, seed: int, registered: list[bool], ir: list[float], dataset: str = "redkitchen",
              scenes: tuple[str, ...] = ("redkitchen",), with_pairs: bool = True) -> Path:
    """A finished run folder: pair i is in scenes[i % len(scenes)] with the given IR and registration."""
    _config(folder, row, seed, dataset)
    pairs = [
        {"pair_id": f"{scenes[i % len(scenes)]}/seq-01/q{i:03d}", "scene": scenes[i % len(scenes)], "seed": seed,
         "step": 10, "IR": ir[i], "PIR": 0.5, "correspondences": 20, "patch_pairs": 4, "RMSE": 0.01 if reg else 0.5,
         "RRE_deg": 1.0, "RTE_m": 0.01, "registered": reg, "pose_source": "ransac"}
        for i, reg in enumerate(registered)
    ]
    if with_pairs:
        write_pairs_jsonl(folder / PAIRS_FILE, pairs)
    write_metrics_json(folder / "metrics.json", _summary(pairs), split="test", pairs=PAIRS_FILE if with_pairs else None)
    return folder


def write_failed_run(folder: Path, row: str, seed: int, message: str, dataset: str = "redkitchen") -> Path:
    _config(folder, row, seed, dataset)
    (folder / "error.txt").write_text(f"Traceback (most recent call last):\n  File ...\n{message}\n")
    return folder


def _flags(count: int, registered: int) -> list[bool]:
    return [i < registered for i in range(count)]


@pytest.fixture()
def sweep(tmp_path: Path) -> Path:
    """Table 5 on redkitchen: full (seeds 0, 1: RR 0.8 / 0.6), + 3D offset (seeds 0, 1: RR 0.5 / 0.5), + 3D + 2D
    offset failed (error.txt), without hinge never ran; a matr run (Tables 1-2) and an unrelated folder."""
    root = tmp_path / "sweep"
    ir_full = [0.6] * 10
    write_run(root / "full" / "0", "full", 0, _flags(10, 8), ir_full)
    write_run(root / "full" / "1", "full", 1, _flags(10, 6), [0.4] * 10)
    write_run(root / "t5_offset3d" / "0", "t5_offset3d", 0, _flags(10, 5), [0.3] * 5 + [0.05] * 5)
    write_run(root / "t5_offset3d" / "1", "t5_offset3d", 1, _flags(10, 5), [0.3] * 10)
    write_failed_run(root / "t5_offset3d_2d" / "0", "t5_offset3d_2d", 0, "RuntimeError: CUDA out of memory (fake)")
    write_run(root / "matr" / "0", "matr", 0, _flags(10, 3), [0.2] * 10)
    (root / "notes").mkdir()
    (root / "notes" / "config.yaml").write_text("something: else\n")  # not a run folder
    return root


# ----------------------------------------------------------------------------------------------------------
# specs


def _numbers(paper) -> list:
    return [v for value in paper.values() for v in (value.values() if isinstance(value, dict) else [value])]


def test_every_table_spec_parses_and_names_existing_presets() -> None:
    specs = load_table_specs()
    assert sorted(specs) == available_tables() == [1, 2, 3, 4, 5, 6]
    presets = set(ablation_presets())
    for number, spec in specs.items():
        assert spec.number == number and spec.label and spec.title and spec.metrics
        for row in spec.rows:
            assert row.built  # every component of every row exists
            assert (row.ablation is None) == row.quoted
            assert row.ablation is None or row.ablation in presets
            numbers = _numbers(row.paper)
            assert numbers and all(isinstance(v, float) and 0.0 <= v <= 100.0 for v in numbers)
            assert set(row.paper) == set(spec.metrics)
    assert specs[2].metrics == ("PIR", "IR", "FMR", "RR") and specs[2].datasets == ("rgbdv2",)
    for number in (1, 3, 4, 5, 6):
        assert specs[number].datasets == ("7scenes",) and len(specs[number].scenes) == 7
    # Tables 1-2: only DMM-Align and the 2D3D-MATR-style row are ours
    for number in (1, 2):
        assert [r.ablation for r in specs[number].rows if not r.quoted] == ["matr", "full"]
    for number in (3, 4, 5, 6):  # the full model is every ablation table's last row
        assert specs[number].rows[-1].ablation == "full"
        assert specs[number].rows[-1].paper == {"IR": 54.5, "FMR": 92.5, "RR": 86.2}


def _latex_rows(tex: str, label: str) -> list[list[float]]:
    index = tex.index(f"\\label{{{label}}}")
    body = tex[tex.rfind("\\begin{table}", 0, index): tex.index("\\end{table}", index)]
    rows = []
    for line in body.splitlines():
        cells = line.strip().rstrip("\\").split("&")
        if len(cells) > 1 and line.strip().endswith("\\\\"):
            try:
                rows.append([float(re.sub(r"\\textbf\{([^}]*)\}", r"\1", c).strip()) for c in cells[1:]])
            except ValueError:
                continue  # the header
    return rows


@pytest.mark.skipif(not PAPER_TEX.is_file(), reason="the paper's LaTeX is not here")
def test_paper_numbers_are_the_latex_tables() -> None:
    tex = PAPER_TEX.read_text(encoding="utf-8")
    specs = load_table_specs()
    table1 = specs[1]
    latex = _latex_rows(tex, table1.label)  # IR rows, then FMR, then RR
    keys = [s.key for s in table1.scenes] + [MEAN]
    for block, metric in enumerate(table1.metrics):
        for index, row in enumerate(table1.rows):
            assert [row.paper_value(metric, key) for key in keys] == latex[block * len(table1.rows) + index], row.name
    for number in (2, 3, 4, 5, 6):
        spec = specs[number]
        assert [[row.paper_value(m) for m in spec.metrics] for row in spec.rows] == _latex_rows(tex, spec.label)


def test_a_spec_naming_an_unknown_preset_or_a_non_number_is_an_error(tmp_path: Path) -> None:
    spec = yaml.safe_load((Path(load_table_spec(5).path)).read_text())
    spec["rows"][0]["ablation"] = "t5_nope"
    (tmp_path / "table5.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TablesError, match="t5_nope"):
        load_table_spec(5, tmp_path)
    spec["rows"][0]["ablation"] = "t5_without_hinge"
    spec["rows"][0]["paper"]["RR"] = "83.8%"
    (tmp_path / "table5.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(TablesError, match="percentage"):
        load_table_spec(5, tmp_path)


# ----------------------------------------------------------------------------------------------------------
# runs and statistics


def test_find_runs_reads_rows_seeds_datasets_and_errors(sweep: Path) -> None:
    runs = {(run.row, run.seed): run for run in find_runs(sweep)}
    assert set(runs) == {("full", 0), ("full", 1), ("t5_offset3d", 0), ("t5_offset3d", 1), ("t5_offset3d_2d", 0),
                         ("matr", 0)}
    assert all(run.dataset == "redkitchen" for run in runs.values())
    failed = runs[("t5_offset3d_2d", 0)]
    assert not failed.ok and failed.error == "error.txt: RuntimeError: CUDA out of memory (fake)"
    assert runs[("full", 0)].ok and len(runs[("full", 0)].pairs) == 10
    _config(sweep / "killed", "t5_without_hinge", 2, "redkitchen")  # a run killed before its test epoch
    (killed,) = [run for run in find_runs(sweep) if run.row == "t5_without_hinge"]
    assert not killed.ok and killed.seed == 2 and "no metrics.json" in killed.error


def test_bootstrap_interval_brackets_the_mean_and_shares_the_pairs(sweep: Path) -> None:
    runs = {(run.row, run.seed): run for run in find_runs(sweep)}
    full = [runs[("full", 0)], runs[("full", 1)]]
    low, high = bootstrap_interval(full, "RR", resamples=500)
    assert low < 0.7 < high and 0.0 <= low and high <= 1.0
    # every pair has the same IR in a run: no pair noise
    assert bootstrap_interval(full, "IR", resamples=200) == pytest.approx((0.5, 0.5))
    assert bootstrap_interval(full, "FMR", resamples=200) == pytest.approx((1.0, 1.0))
    # FMR per pair: IR >= the run's fmr ratio (half the pairs of seed 0 are below it)
    offset = [runs[("t5_offset3d", 0)]]
    assert bootstrap_interval(offset, "FMR", scene="redkitchen", resamples=300)[0] < 0.5
    assert bootstrap_interval(offset, "FMR", scene="chess", resamples=10) is None  # no such scene
    assert bootstrap_interval(full, "RR", resamples=300, seed=3) == bootstrap_interval(full, "RR", resamples=300, seed=3)


def test_table5_in_markdown(sweep: Path) -> None:
    text = render_tables(sweep, ["5"], "md", resamples=300)
    assert "### Table 5: Effect of the differentiable geometric hinge on 7-Scenes (redkitchen)" in text
    lines = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines() if line.startswith("| ")}
    full = lines["+ 3D offset + 2D offset + uncertainty weighting"]
    # RR: seeds 0.8 and 0.6 -> 70.0 +- 14.1, the best of the column; its interval; the paper's 86.2
    assert re.search(r"\| \*\*70\.0\*\* ± 14\.1 \[\d+\.\d, \d+\.\d\] \(86\.2\) \|", full), full
    assert "| 0, 1 |" in full
    offset = lines["+ 3D offset only"]
    assert "| 50.0 ± 0.0 [" in offset and "(84.7)" in offset  # RR, not the best
    # IR (0.175, 0.3) and FMR (0.5, 1.0) below the full model's (0.6 / 0.4 and 1.0): nothing bold
    assert "| 23.8 ± 8.8 [" in offset and "| 75.0 ± 35.4 [" in offset and "**" not in offset
    missing = lines["Without hinge"]
    assert "| missing |" in missing and "- (83.8)" in missing
    failed = lines["+ 3D offset + 2D offset"]
    assert "| missing (failed) |" in failed
    assert "RuntimeError: CUDA out of memory (fake)" in text
    assert "no run folder of model.name=t5_without_hinge on redkitchen" in text
    assert "the paper's numbers (in parentheses) are on 7scenes" in text


def test_table1_shows_the_runs_scene_and_marks_quoted_rows(sweep: Path) -> None:
    text = render_tables(sweep, [1], "md", resamples=0)
    assert "| Model | Seeds | Kitchen | Mean |" in text  # the redkitchen sample: its scene, not all seven
    rows = [line for line in text.splitlines() if line.startswith("| FCGF")]
    assert len(rows) == 3 and all("*(quoted)* | quoted | - (" in row for row in rows)
    ir_block = text.split("**Inlier Ratio (%)**")[1].split("**Feature Matching Recall (%)**")[0]
    dmm = next(line for line in ir_block.splitlines() if line.startswith("| DMM-Align"))
    # IR of the full model: 0.6 and 0.4 -> 50.0 +- 14.1, bold over matr's 20.0; the paper's Kitchen 55.6, mean 54.5
    assert dmm == "| DMM-Align | 0, 1 | **50.0** ± 14.1 (55.6) | **50.0** ± 14.1 (54.5) |"
    matr = next(line for line in ir_block.splitlines() if line.startswith("| 2D3D-MATR"))
    assert matr == "| 2D3D-MATR | 0 | 20.0 (52.5) | 20.0 (50.1) |"


def test_a_seven_scenes_ablation_table_gets_its_per_scene_block(tmp_path: Path) -> None:
    scenes = ("7scenes-chess", "7scenes-fire")
    write_run(tmp_path / "a", "full", 0, _flags(8, 6), [0.5] * 8, dataset="7scenes", scenes=scenes)
    write_run(tmp_path / "b", "t4_strict_ds", 0, _flags(8, 2), [0.5] * 8, dataset="7scenes", scenes=scenes,
              with_pairs=False)
    text = render_tables(tmp_path, [4], "md", resamples=100)
    assert "(7scenes)" in text and "are on 7scenes" not in text
    assert "**Registration Recall (%), per scene**" in text
    assert "| Matching formulation | Seeds | Chess | Fire | Heads | Office | Pump | Kitchen | Stairs | Mean |" in text
    assert "no interval, a run has no pairs.jsonl" in text


def test_latex_and_csv(sweep: Path) -> None:
    latex = render_tables(sweep, [5], "latex", resamples=200)
    assert latex.count(r"\begin{tabular}") == 1 and r"\label{tab:hinge_main:regenerated:redkitchen}" in latex
    assert re.search(r"\\textbf\{70\.0\} \$\\pm\$14\.1 \{\\scriptsize \[\d+\.\d, \d+\.\d\]\} \{\\scriptsize \(86\.2\)\}",
                     latex)
    assert r"Without hinge & missing & -- {\scriptsize (53.2)}" in latex
    assert r"+ 3D offset + 2D offset & missing (failed) & --" in latex
    assert "RuntimeError: CUDA out of memory (fake)" in latex
    table1 = render_tables(sweep, [1], "latex", resamples=0)
    assert r"Diff$^2$I2P$^\dagger$ & quoted" in table1 and r"\multicolumn{4}{c}{Inlier Ratio (\%)}" in table1

    rows = list(csv.DictReader(io.StringIO(render_tables(sweep, [5], "csv", resamples=200))))
    assert len(rows) == 4 * 3  # rows x metrics (one scene: no per-scene block)
    by = {(r["ablation"], r["metric"]): r for r in rows}
    full = by[("full", "RR")]
    assert (full["status"], full["seeds"], full["runs"], full["scene"], full["paper"], full["best"]) == (
        "ok", "0 1", "2", MEAN, "86.2", "1")
    assert float(full["mean"]) == pytest.approx(70.0) and float(full["std"]) == pytest.approx(100 * np.std([0.8, 0.6], ddof=1), abs=1e-3)
    assert float(full["ci_low"]) <= 70.0 <= float(full["ci_high"])
    missing = by[("t5_without_hinge", "RR")]
    assert (missing["status"], missing["mean"], missing["paper"], missing["best"]) == ("missing", "", "83.8", "0")


def test_build_tables_on_no_runs_shows_every_row_missing(tmp_path: Path) -> None:
    (table,) = build_tables(load_table_spec(3), [], resamples=0)
    assert table.dataset == "7scenes" and [r.status for r in table.rows] == ["missing"] * 4


def test_cli_errors_and_output_file(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tables", str(tmp_path / "nope")]) == 2
    assert "no such sweep folder" in capsys.readouterr().err
    assert main(["tables", str(sweep), "--table", "9"]) == 2
    err = capsys.readouterr().err
    assert "unknown table '9'" in err and "1, 2, 3, 4, 5, 6" in err
    out = tmp_path / "t5.md"
    assert main(["tables", str(sweep), "--table", "table5", "--out", str(out), "--resamples", "50"]) == 0
    assert out.read_text().startswith("### Table 5")
    assert main(["tables", str(sweep), "--table", "3", "--format", "csv", "--resamples", "0"]) == 0
    assert capsys.readouterr().out.startswith("table,label,dataset,row")


def test_help_explains(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["tables", "--help"])
    out = capsys.readouterr().out
    for text in ("SWEEP_DIR", "--table", "--format", "model.name", "bootstrap", "missing"):
        assert text in out
    assert main([]) == 0 and "tables" in capsys.readouterr().out
