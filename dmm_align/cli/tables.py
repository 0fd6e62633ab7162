"""``dmm-align tables``: the paper's Tables 1-6 regenerated from a sweep's run folders."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "run_tables"]

_DESCRIPTION = """\
Renders the paper's tables from the runs under SWEEP_DIR, each in the paper's layout with the paper's
numbers beside ours.

Runs: every folder under SWEEP_DIR with a metrics.json (or an error.txt, or a run config.yaml without
metrics: a failed or unfinished run). Its config.yaml gives the row (model.name: the ablation preset, e.g.
t5_offset3d), the seed and the dataset (data.name); its metrics.json the numbers, and its pairs.jsonl
(schema 2) the per-pair values of the bootstrap. Runs are grouped by row and dataset.

Tables: the specs in ablations/tables/table<N>.yaml (rows, presets, metrics, the paper's numbers). Tables 1
and 3-6 are on 7-Scenes (Table 1 per scene and mean, Tables 3-6 the mean, with a per-scene block when the
runs have several scenes), Table 2 on RGB-D Scenes V2 (PIR / IR / FMR / RR). A table is shown once per
dataset its rows have runs on: runs on the redkitchen sample show that scene, the paper's (7-Scenes)
numbers beside.

Cells, in percent: mean +- std over seeds, [a 95 % bootstrap interval over the test pairs], (the paper's
number); the best of our rows per column in bold. Quoted rows (other published methods) have only the
paper's numbers; a row without runs is "missing", with the error of its failed run folder (error.txt, or
what is absent) in the notes below the table. CSV: one line per cell, numbers in percent.

  dmm-align train ablation=t5_offset3d data=redkitchen seed=0 hydra.run.dir=sweeps/t5/offset3d_s0
  dmm-align tables sweeps/t5 --table 5
  dmm-align tables sweeps/t5 --table 5 --format latex --out table5.tex

Exit codes: 0 when the tables were written; 2 on a missing sweep folder, an unknown table or a bad spec.
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Registers ``tables`` on the ``dmm-align`` subcommand parsers."""
    parser = subparsers.add_parser(
        "tables", help="the paper's Tables 1-6 from a sweep's run folders", description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("sweep_dir", type=Path, metavar="SWEEP_DIR", help="the folder holding the run folders")
    parser.add_argument("--table", action="append", metavar="N", dest="tables",
                        help="a table to render (1-6, or table4); repeat for several (default: all)")
    parser.add_argument("--format", choices=("md", "latex", "csv"), default="md", help="output format (default md)")
    parser.add_argument("--out", type=Path, metavar="FILE", help="write here instead of stdout")
    parser.add_argument("--dataset", action="append", metavar="NAME", dest="datasets",
                        help="show the tables on this data.name only (repeatable; default: every dataset with runs)")
    parser.add_argument("--resamples", type=int, default=1000, metavar="B",
                        help="bootstrap replicates of the interval (default 1000; 0: no interval)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    parser.set_defaults(func=run_tables)
    return parser


def run_tables(args: argparse.Namespace) -> int:
    from dmm_align.tables import TablesError, render_tables

    if args.resamples < 0:
        print("dmm-align tables: --resamples must be >= 0", file=sys.stderr)
        return 2
    try:
        text = render_tables(args.sweep_dir, args.tables, args.format, args.datasets, args.resamples, args.seed)
    except TablesError as error:
        print(f"dmm-align tables: {error}", file=sys.stderr)
        return 2
    if args.out is None:
        sys.stdout.write(text)
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text, encoding="utf-8")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0
