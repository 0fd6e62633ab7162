"""Tables 3 (the coupling) and 6 (the teacher's conditioning) from one sweep folder, beside the paper's numbers.

    python benchmarks/closed_loop.py SWEEP_DIR [SWEEP_DIR ...]   # writes benchmarks/results/table{3,6}.{json,md}

The rows are trained by ``dmm-align sweep`` into one folder, so that the full model, the last row of both
tables, is trained once (a sweep skips a run whose config and code it has already finished). The interim
budget fine-tunes each seed's trained ``partial_ds_dustbin_diffusion`` matcher
(``conf/experiment/bench_redkitchen_closed_loop_short.yaml``)::

    COMMON="data=redkitchen data.raw_root=<the 7-Scenes redkitchen sample> logger=csv sweep_dir=SWEEP_DIR \\
        experiment=bench_redkitchen_closed_loop_short init_weights=<matcher of seed \\${seed}>/last.ckpt"
    dmm-align sweep table3 rows=t3_diffusion_only seeds=0,1 $COMMON
    dmm-align sweep table3 rows=full,t3_distillation_only,t3_coexistence seeds=0,1 $COMMON \\
        model.teacher.warmup_steps=150
    dmm-align sweep table6 seeds=0,1 $COMMON model.teacher.warmup_steps=150

(``t3_diffusion_only`` has no teacher, so it gets no teacher override.) Each row's cells are the protocol's
IR / FMR / RR (PnP-RANSAC on the final correspondences) and the hinge's own pose's RR, mean +- std over the
seeds; beside them the difference to the full model with a 95 % paired bootstrap interval over the pairs and
the seeds (``benchmarks/compare.py``), and the training losses that say whether the teacher learned and how
large its distillation term was (the CSV log's first and last logged values: ``logger=csv``). The paper's
numbers (7-Scenes, 3000-step-scale training) are read from ``ablations/tables/table{3,6}.yaml``.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, add_allow_dirty, markdown_table, require_committed_code, write_json
from compare import CompareError, compare, load_run
from table5 import _cell  # 'mean +- std (each seed)', as Table 5's

from dmm_align.tables import TableSpec, load_table_spec

OUT_DIR = ROOT / "benchmarks" / "results"
TABLES = (3, 6)
REFERENCE = "full"
"""The row every other row is compared with: the full model, the last row of both tables."""

LOSSES = ("train/teacher", "train/distill", "train/diff", "train/pose", "train/loss")
"""The CSV log's training terms the tables report (the teacher's own denoising loss, the distillation into
the student, the matrix diffusion's loss, the hinge's pose loss, the weighted total)."""

SMOOTH = 3
"""Logged values averaged at each end of a run's curve (steps are logged every 20)."""


def seed_folders(sweep_dirs: list[Path], ablation: str) -> dict[int, Path]:
    """``{seed: SWEEP_DIR/<ablation>/seed<k>}`` of the runs that finished (their ``metrics.json`` exists), over
    every sweep folder.

    Raises:
        SystemExit: two folders hold a finished run of the same row and seed (which one counts is unclear).
    """
    found: dict[int, Path] = {}
    for sweep_dir in sweep_dirs:
        for folder in sorted((sweep_dir / ablation).glob("seed*")):
            if folder.name[4:].isdigit() and (folder / "metrics.json").is_file():
                seed = int(folder.name[4:])
                if seed in found:
                    raise SystemExit(f"{found[seed]} and {folder}: two finished runs of {ablation} seed {seed}")
                found[seed] = folder
    return found


def loss_curve(folder: Path) -> dict[str, dict[str, float]]:
    """``{term: {first, last, steps}}`` of the run's CSV log: the mean of the first and of the last
    :data:`SMOOTH` logged values of each term of :data:`LOSSES` the run logged."""
    values: dict[str, list[float]] = {}
    for path in sorted(folder.glob("csv/version_*/metrics.csv")):
        with path.open(newline="") as handle:
            for line in csv.DictReader(handle):
                for name in LOSSES:
                    if line.get(name) not in (None, ""):
                        values.setdefault(name, []).append(float(line[name]))
    return {
        name: {"first": statistics.mean(v[:SMOOTH]), "last": statistics.mean(v[-SMOOTH:]), "logged": len(v)}
        for name, v in values.items()
    }


def _commit(folder: Path) -> str:
    job = folder / "sweep_job.json"
    if not job.is_file():
        return "unknown"
    return str(json.loads(job.read_text()).get("commit", "unknown"))[:7]


def row_result(folders: dict[int, Path]) -> dict[str, Any]:
    """Per-seed test metrics, the hinge's RR, losses and commits of one row's runs."""
    metrics = {seed: json.loads((folder / "metrics.json").read_text()) for seed, folder in folders.items()}
    overall = {seed: m["overall"] for seed, m in metrics.items()}
    return {
        "seeds": sorted(folders),
        "num_pairs": sorted({int(m["num_pairs"]) for m in metrics.values()}),
        **{name: [overall[s].get(name) for s in sorted(folders)] for name in ("IR", "FMR", "RR", "PIR")},
        "RR_dpnp": [((metrics[s].get("extra_poses") or {}).get("dpnp") or {}).get("overall", {}).get("RR")
                    for s in sorted(folders)],
        "losses": {str(s): loss_curve(folders[s]) for s in sorted(folders)},
        "git_commit": sorted({_commit(folder) for folder in folders.values()}),
        "runs": [str(folders[s]) for s in sorted(folders)],
    }


def vs_reference(row: dict[str, Any], reference: dict[str, Any]) -> dict[str, Any]:
    """The row minus the full model, RR and IR, on the seeds both have, with a 95 % paired bootstrap interval."""
    seeds = [s for s in row["seeds"] if s in reference["seeds"]]
    if not seeds:
        return {}
    runs_ref = [load_run(reference["runs"][reference["seeds"].index(s)]) for s in seeds]
    runs_row = [load_run(row["runs"][row["seeds"].index(s)]) for s in seeds]
    keep = ("difference", "interval", "beyond_noise", "num_pairs", "resamples")
    return {metric: {k: v for k, v in compare(runs_ref, runs_row, metric).items() if k in keep}
            for metric in ("RR", "IR")}


def table(spec: TableSpec, sweep_dirs: list[Path]) -> dict[str, Any]:
    """The spec's rows with their runs' results (from every sweep folder) and the paper's numbers."""
    results = {row.ablation: row_result(seed_folders(sweep_dirs, row.ablation))
               for row in spec.rows if row.ablation is not None and not row.quoted and row.built}
    rows = []
    for row in spec.rows:
        result = results.get(row.ablation, {"seeds": []})
        entry = {"row": row.name, "ablation": row.ablation, "paper": dict(row.paper), **result}
        if row.ablation != REFERENCE and result["seeds"] and results.get(REFERENCE, {}).get("seeds"):
            entry["vs_full"] = vs_reference(result, results[REFERENCE])
        rows.append(entry)
    return {"table": spec.number, "title": spec.title, "sweep_dirs": [str(d) for d in sweep_dirs], "rows": rows}


def _difference(row: dict[str, Any], metric: str) -> str:
    found = (row.get("vs_full") or {}).get(metric)
    if not found:
        return "-"
    low, high = found["interval"]
    return f"{100 * found['difference']:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"


def _loss(row: dict[str, Any], name: str) -> str:
    """'first -> last' of one term, each the mean over the seeds; '-' when no seed logged it."""
    curves = [c[name] for c in (row.get("losses") or {}).values() if name in c]
    if not curves:
        return "-"
    return f"{statistics.mean(c['first'] for c in curves):.3g} -> {statistics.mean(c['last'] for c in curves):.3g}"


def markdown(result: dict[str, Any]) -> str:
    headers = ["Row", "preset", "IR (%)", "FMR (%)", "RR (%)", "RR DPnP (%)", "RR - full", "IR - full",
               "teacher loss", "distill loss", "paper IR / FMR / RR"]
    body = []
    for row in result["rows"]:
        paper = row["paper"]
        body.append([
            row["row"], f"`{row['ablation']}`", _cell(row.get("IR", [])), _cell(row.get("FMR", [])),
            _cell(row.get("RR", [])), _cell(row.get("RR_dpnp", [])), _difference(row, "RR"),
            _difference(row, "IR"), _loss(row, "train/teacher"), _loss(row, "train/distill"),
            f"{paper.get('IR')} / {paper.get('FMR')} / {paper.get('RR')}",
        ])
    seeds = sorted({s for row in result["rows"] for s in row["seeds"]})
    pairs = sorted({n for row in result["rows"] for n in row.get("num_pairs", [])})
    commits = sorted({c for row in result["rows"] for c in row.get("git_commit", [])})
    lines = [
        f"# Table {result['table']}: {result['title']} (interim rows)",
        "",
        (f"Sweeps {', '.join(f'`{d}`' for d in result['sweep_dirs'])}, seeds {', '.join(map(str, seeds)) or '-'}, "
        f"{'/'.join(map(str, pairs)) or '-'} test pairs, commits {', '.join(commits) or '-'}. Each cell: mean "
        "+- std over seeds (each seed's value). RR: PnP-RANSAC (the protocol); RR DPnP: the hinge's own pose. "
        "`- full`: the row minus the full model in points, with a 95 % paired bootstrap interval over the pairs "
        "and the seeds. Losses: the first -> last logged training value (mean of "
        f"{SMOOTH} logged steps at each end, mean over seeds). The paper's numbers are its 7-Scenes table."),
        "",
        f"`python benchmarks/closed_loop.py {' '.join(result['sweep_dirs'])}`",
        "",
        markdown_table(headers, body),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep_dirs", type=Path, nargs="+", metavar="SWEEP_DIR",
                        help="sweep folders (<row>/seed<k> run folders); several when seeds ran in separate sweeps")
    parser.add_argument("--tables", type=int, nargs="+", default=list(TABLES), choices=TABLES)
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="where table<N>.{json,md} go")
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    require_committed_code(args.allow_dirty, [args.out / f"table{n}.json" for n in args.tables], "--out DIR")
    for sweep_dir in args.sweep_dirs:
        if not sweep_dir.is_dir():
            parser.error(f"{sweep_dir}: no such sweep folder")
    for number in args.tables:
        try:
            result = table(load_table_spec(ROOT / "ablations" / "tables" / f"table{number}.yaml"), args.sweep_dirs)
        except CompareError as error:
            parser.exit(1, f"closed_loop.py: {error}\n")
        write_json(args.out / f"table{number}.json", result)
        (args.out / f"table{number}.md").write_text(markdown(result))
        print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
