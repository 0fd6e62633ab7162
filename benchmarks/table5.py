"""Table 5 (the differentiable hinge) from the training records, beside the paper's numbers.

    python benchmarks/table5.py                      # tables from benchmarks/results/train_records.json
    python benchmarks/table5.py --evals benchmarks/runs/redkitchen/bench_redkitchen_table5_eval

The rows are trained by ``benchmarks/train_matchers.py`` (one budget, every row, each seed fine-tuning its own
trained partial_ds_dustbin checkpoint: ``conf/experiment/bench_redkitchen_table5.yaml``):

    python benchmarks/train_matchers.py --dataset redkitchen --budget bench_redkitchen_table5 \\
        --presets partial_ds_dustbin hinge_offset3d hinge_offset3d_2d hinge_offset3d_2d_uncertainty \\
        --seeds 0 --no-fine-chance init_weights=<seed 0's partial_ds_dustbin last.ckpt>

IR / FMR / RR are the protocol's (PnP-RANSAC on the final correspondences); "RR (DPnP)" is the hinge's own
pose on the same pairs (``metrics.json``'s ``extra_poses.dpnp``), absent for the row without a hinge. These
rows are interim: they switch the axes that exist (partial DS + dustbin, no matrix diffusion, no teacher), so
they are not the paper's rows, whose numbers (7-Scenes, the full model's other axes on) stand beside them for
reference. With ``--evals DIR`` (folders ``<preset>-s<seed>`` with ``pairs.jsonl``: ``dmm-align eval
ckpt_path=<the run's last.ckpt> seed=<its seed> data.max_pairs.test=null``), each hinge row also gets its
difference to the row without a hinge with a 95 % paired bootstrap interval over pairs and seeds
(``benchmarks/compare.py``). Writes ``<out>/table5.{json,md}`` (``--out``, default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, add_allow_dirty, markdown_table, require_committed_code, write_json  # noqa: E402
from compare import compare, load_run  # noqa: E402

RECORDS = RESULTS / "train_records.json"
NAME = "table5"  # of the table's files in --out

ROWS = (
    ("Without hinge", "partial_ds_dustbin", {"IR": 53.2, "FMR": 92.1, "RR": 83.8}),
    ("+ 3D offset", "hinge_offset3d", {"IR": 53.7, "FMR": 92.2, "RR": 84.7}),
    ("+ 3D offset + 2D offset", "hinge_offset3d_2d", {"IR": 54.1, "FMR": 92.4, "RR": 85.5}),
    ("+ 3D + 2D offset + uncertainty weighting", "hinge_offset3d_2d_uncertainty", {"IR": 54.5, "FMR": 92.5, "RR": 86.2}),
)
"""(row, preset, the paper's Table 5 numbers on 7-Scenes in %)."""


def _runs(records: list[dict[str, Any]], dataset: str, budget: str, preset: str) -> list[dict[str, Any]]:
    """The test records of one preset, one per seed (the last one recorded), by seed."""
    chosen: dict[int, dict[str, Any]] = {}
    for record in records:
        if (record.get("dataset"), record.get("budget"), record.get("preset"), record.get("split")) == (
            dataset, budget, preset, "test"
        ):
            chosen[int(record["seed"])] = record
    return [chosen[seed] for seed in sorted(chosen)]


def _dpnp_rr(record: dict[str, Any]) -> float | None:
    return ((record.get("extra_poses") or {}).get("dpnp") or {}).get("RR")


def _cell(values: list[float | None]) -> str:
    """'mean +- std (s0 / s1 ...)' in %; '-' without values."""
    present = [v for v in values if v is not None]
    if not present:
        return "-"
    each = " / ".join("-" if v is None else f"{100 * v:.1f}" for v in values)
    if len(present) == 1:
        return f"{100 * present[0]:.1f} ({each})"
    return f"{100 * statistics.mean(present):.1f} +- {100 * statistics.stdev(present):.1f} ({each})"


def table(records: list[dict[str, Any]], dataset: str, budget: str) -> dict[str, Any]:
    """The rows with their per-seed metrics and the paper's numbers."""
    rows = []
    for name, preset, paper in ROWS:
        runs = _runs(records, dataset, budget, preset)
        rows.append({
            "row": name,
            "preset": preset,
            "seeds": [int(r["seed"]) for r in runs],
            "num_pairs": sorted({int(r["num_pairs"]) for r in runs}),
            "IR": [r["IR"] for r in runs],
            "FMR": [r["FMR"] for r in runs],
            "RR": [r["RR"] for r in runs],
            "RR_dpnp": [_dpnp_rr(r) for r in runs],
            "wall_s": [r.get("wall_s") for r in runs],
            "git_commit": sorted({str(r.get("git_commit")) for r in runs}),
            "paper": paper,
        })
    return {"dataset": dataset, "budget": budget, "rows": rows}


def add_intervals(result: dict[str, Any], evals: Path) -> None:
    """Each hinge row's RR and IR minus the row without a hinge, with a 95 % paired bootstrap interval."""
    def runs(row: dict[str, Any]) -> list[Any]:
        return [load_run(evals / f"{row['preset']}-s{seed}") for seed in row["seeds"]]

    base = result["rows"][0]
    for row in result["rows"][1:]:
        row["vs_without_hinge"] = {
            metric: {key: value for key, value in compare(runs(base), runs(row), metric).items()
                     if key in ("difference", "interval", "beyond_noise", "num_pairs", "resamples")}
            for metric in ("RR", "IR")
        }
    result["evals"] = str(evals)


def _difference(row: dict[str, Any], metric: str) -> str:
    found = (row.get("vs_without_hinge") or {}).get(metric)
    if found is None:
        return "-"
    low, high = found["interval"]
    return f"{100 * found['difference']:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"


def markdown(result: dict[str, Any]) -> str:
    headers = ["Hinge variant", "preset", "IR (%)", "FMR (%)", "RR (%)", "RR DPnP (%)", "RR - without hinge",
               "IR - without hinge", "paper IR / FMR / RR"]
    body = []
    for row in result["rows"]:
        paper = row["paper"]
        body.append([
            row["row"], f"`{row['preset']}`", _cell(row["IR"]), _cell(row["FMR"]), _cell(row["RR"]),
            _cell(row["RR_dpnp"]), _difference(row, "RR"), _difference(row, "IR"),
            f"{paper['IR']} / {paper['FMR']} / {paper['RR']} (paper)",
        ])
    seeds = sorted({s for row in result["rows"] for s in row["seeds"]})
    pairs = sorted({n for row in result["rows"] for n in row["num_pairs"]})
    commits = sorted({c for row in result["rows"] for c in row["git_commit"]})
    lines = [
        "# Table 5: the differentiable hinge (interim rows)",
        "",
        f"{result['dataset']}, budget `{result['budget']}`, seeds {', '.join(map(str, seeds)) or '-'}, "
        f"{'/'.join(map(str, pairs)) or '-'} test pairs, commits {', '.join(commits) or '-'}. Each cell: mean +- std "
        "over seeds (each seed's value). RR: PnP-RANSAC (the protocol); RR DPnP: the hinge's own pose. The "
        "paper's numbers are its Table 5 on 7-Scenes with every other axis of the full model on; these rows "
        "switch only the axes that exist (partial DS + dustbin, no matrix diffusion, no teacher). The "
        "differences to the row without a hinge are in points, with a 95 % paired bootstrap interval over the "
        "pairs and the seeds (`benchmarks/compare.py`, per-pair results of each checkpoint re-evaluated).",
        "",
        "`python benchmarks/table5.py" + (f" --evals {result['evals']}" if result.get("evals") else "")
        + "` (from `benchmarks/results/train_records.json`)",
        "",
        markdown_table(headers, body),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="redkitchen")
    parser.add_argument("--budget", default="bench_redkitchen_table5")
    parser.add_argument("--records", type=Path, default=RECORDS, help="the training records (JSON list)")
    parser.add_argument("--evals", type=Path, default=None,
                        help="folder of <preset>-s<seed> evaluations with pairs.jsonl (adds the intervals)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"folder of {NAME}.{{json,md}}")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    require_committed_code(args.allow_dirty, [args.out])  # the table is a record of this script's code too
    if not args.records.is_file():
        parser.error(f"{args.records}: no training records")
    records = json.loads(args.records.read_text())
    result = table(records, args.dataset, args.budget)
    if args.evals is not None:
        add_intervals(result, args.evals)
    write_json(args.out / f"{NAME}.json", result)
    (args.out / f"{NAME}.md").write_text(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
