"""Table 4 (the matching-matrix formulations and the matrix diffusion) from the training records, beside the
paper's numbers.

    python benchmarks/table4.py        # tables from benchmarks/results/train_records.json

The rows are trained from scratch by ``benchmarks/train_matchers.py`` on one budget per dataset
(``bench_redkitchen_hour`` on redkitchen, ``bench_synthetic_seen_hour`` on synthetic; 3000 steps), e.g.

    python benchmarks/train_matchers.py --dataset redkitchen --budget bench_redkitchen_hour \\
        --presets strict_ds partial_ds partial_ds_dustbin partial_ds_dustbin_diffusion --seeds 0 1 \\
        data.raw_root=<the 7-Scenes redkitchen sample>

These rows are interim: they switch the axes that exist without the hinge and the teacher (the paper's rows
have every other axis of the full model on), so the last row is ``partial_ds_dustbin_diffusion``
(partial DS + dustbin + the geometry-aware matrix diffusion, one refinement round, RANSAC poses in the loop).
The paper's numbers (7-Scenes) are read from ``ablations/tables/table4.yaml``. What the refinement does on
the same checkpoints (off vs on, with intervals): ``benchmarks/refinement_effect.py``. Writes
``benchmarks/results/table4.{json,md}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, add_allow_dirty, markdown_table, require_committed_code, write_json  # noqa: E402
from table5 import _cell, _runs  # noqa: E402

RECORDS = ROOT / "benchmarks" / "results" / "train_records.json"
SPEC = ROOT / "ablations" / "tables" / "table4.yaml"
OUT = ROOT / "benchmarks" / "results" / "table4"

INTERIM_PRESETS = {
    "t4_strict_ds": "strict_ds",
    "t4_partial_ds": "partial_ds",
    "t4_partial_ds_dustbin": "partial_ds_dustbin",
    "full": "partial_ds_dustbin_diffusion",
}
"""The table spec's row (its ablation) -> the interim preset that switches the same axis."""

BUDGETS = (("redkitchen", "bench_redkitchen_hour"), ("synthetic", "bench_synthetic_seen_hour"))


def table(records: list[dict[str, Any]], spec: dict[str, Any], dataset: str, budget: str) -> dict[str, Any]:
    """The spec's rows with their interim preset's per-seed test metrics and the paper's numbers."""
    rows = []
    for row in spec["rows"]:
        preset = INTERIM_PRESETS[row["ablation"]]
        runs = _runs(records, dataset, budget, preset)
        rows.append({
            "row": row["name"],
            "ablation": row["ablation"],
            "preset": preset,
            "seeds": [int(r["seed"]) for r in runs],
            "num_pairs": sorted({int(r["num_pairs"]) for r in runs}),
            **{metric: [r[metric] for r in runs] for metric in ("IR", "FMR", "RR", "PIR")},
            "wall_s": [r.get("wall_s") for r in runs],
            "git_commit": sorted({str(r.get("git_commit")) for r in runs}),
            "paper": row["paper"],
        })
    return {"dataset": dataset, "budget": budget, "rows": rows}


def markdown(results: list[dict[str, Any]]) -> str:
    headers = ["Matching formulation", "preset", "PIR (%)", "IR (%)", "FMR (%)", "RR (%)", "train + test (min)",
               "paper IR / FMR / RR"]
    lines = [
        "# Table 4: the matching-matrix formulations and the matrix diffusion (interim rows)",
        "",
        "Each cell: mean +- std over seeds (each seed's value), the last checkpoint of a fixed 3000-step budget "
        "trained from scratch. These rows switch only the axes that exist without the hinge and the teacher; "
        "the paper's numbers are its Table 4 on 7-Scenes with every other axis of the full model on. "
        "`python benchmarks/table4.py` (from `benchmarks/results/train_records.json`); the same checkpoints "
        "with the refinement off and on: \"Refinement effect\".",
        "",
    ]
    for result in results:
        body = []
        for row in result["rows"]:
            paper = row["paper"]
            minutes = [None if w is None else w / 60 for w in row["wall_s"]]
            body.append([
                row["row"], f"`{row['preset']}`", _cell(row["PIR"]), _cell(row["IR"]), _cell(row["FMR"]),
                _cell(row["RR"]), " / ".join("-" if m is None else f"{m:.0f}" for m in minutes) or "-",
                f"{paper['IR']} / {paper['FMR']} / {paper['RR']} (paper)",
            ])
        seeds = sorted({s for row in result["rows"] for s in row["seeds"]})
        pairs = sorted({n for row in result["rows"] for n in row["num_pairs"]})
        commits = sorted({c for row in result["rows"] for c in row["git_commit"]})
        lines += [
            f"## {result['dataset']}, budget `{result['budget']}`",
            "",
            f"Seeds {', '.join(map(str, seeds)) or '-'}, {'/'.join(map(str, pairs)) or '-'} test pairs, commits "
            f"{', '.join(commits) or '-'}.",
            "",
            markdown_table(headers, body),
            "",
        ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--records", type=Path, default=RECORDS, help="the training records (JSON list)")
    parser.add_argument("--out", type=Path, default=OUT.parent, help="where table4.{json,md} go")
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    out = args.out / OUT.name
    require_committed_code(args.allow_dirty, [out.with_suffix(".json")], "--out DIR")
    if not args.records.is_file():
        parser.error(f"{args.records}: no training records")
    records = json.loads(args.records.read_text())
    spec = yaml.safe_load(SPEC.read_text())
    results = [table(records, spec, dataset, budget) for dataset, budget in BUDGETS]
    write_json(out.with_suffix(".json"), results)
    out.with_suffix(".md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
