"""Generalization against the number of training rooms: a preset trained on N generated rooms, tested on
rooms no run trained on.

    python benchmarks/rooms_curve.py [--rooms 4 16 64] [--test-rooms 8] [--steps 3000]
        [--preset matr_baseline] [--seeds 0] [--jobs 2]

One synthetic benchmark is generated with ``max(--rooms)`` training rooms, one validation room and
``--test-rooms`` test rooms (``SyntheticConfig.rooms_per_split``); the run for N rooms trains on the first N
training rooms (``data.splits``) and every run tests on the same test rooms, so what a run is tested on does
not change with N. Each run is

    dmm-align train experiment=bench_synthetic_hour model=PRESET seed=S trainer.max_steps=STEPS \\
        ++data.reader.generator.rooms_per_split=[MAX,1,TEST] data.splits={train: [first N], ...} \\
        trainer.limit_val_batches=0 hydra.run.dir=benchmarks/runs/rooms_curve/<preset>-<N>rooms-s<S>

with no validation pass (nothing is selected on the test rooms: the final weights are tested, on every test
pair, with the protocol's RANSAC). ``--jobs`` runs go at a time with the cores shared out
(``OMP_NUM_THREADS``); a run folder that holds its test metrics is not trained again, so the command picks up
where a killed one stopped.

Per number of rooms it records the test PIR, the fine stage's top-1 and its chance (the ``fine_top1`` and
``fine_top1_chance`` diagnostics of metrics.json: of the candidate patch pairs' rows that have a GT point, the
fraction whose highest-scoring point is the GT point, and the same for a random point of the patch), IR, FMR,
RR with a 95 % bootstrap interval over the test pairs, and the training minutes. Appends to
``benchmarks/results/rooms_curve.json`` (a record per preset, steps and seeds, replacing the earlier one) and
rewrites ``rooms_curve.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT, RUNS, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.cli.evaluations import run_children  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "rooms_curve"
TRAIN_LOG = "train.log"
METRICS = ("PIR", "IR", "FMR", "RR")
DIAGNOSTICS = ("fine_top1", "fine_top1_chance")
SEQUENCE = "seq-01"


def room_splits(rooms: int, most_rooms: int, test_rooms: int) -> dict[str, list[str]]:
    """The splits of the run on ``rooms`` training rooms of a benchmark generated with ``most_rooms`` training
    rooms, then one validation room, then ``test_rooms`` test rooms (the generator numbers them in that
    order)."""
    if not 1 <= rooms <= most_rooms:
        raise ValueError(f"rooms must be in [1, {most_rooms}], got {rooms}")
    names = [f"room_{index:03d}/{SEQUENCE}" for index in range(most_rooms + 1 + test_rooms)]
    return {"train": names[:rooms], "val": names[most_rooms:most_rooms + 1], "test": names[most_rooms + 1:]}


def _hydra_list(values: Sequence[str]) -> str:
    return "[" + ",".join(f"'{value}'" for value in values) + "]"


def train_overrides(preset: str, rooms: int, most_rooms: int, test_rooms: int, steps: int, seed: int,
                    run_dir: Path) -> list[str]:
    """The ``dmm-align train`` overrides of one run (see the module docstring)."""
    splits = room_splits(rooms, most_rooms, test_rooms)
    return [
        "experiment=bench_synthetic_hour", f"model={preset}", f"seed={seed}", f"trainer.max_steps={steps}",
        f"++data.reader.generator.rooms_per_split=[{most_rooms},1,{test_rooms}]",
        "data.splits={" + ",".join(f"{split}:{_hydra_list(names)}" for split, names in splits.items()) + "}",
        "trainer.limit_val_batches=0", "trainer.enable_progress_bar=false", "logger=none",
        f"hydra.run.dir={run_dir}",
    ]


def run_folder(runs: Path, preset: str, rooms: int, seed: int) -> Path:
    return runs / f"{preset}-{rooms}rooms-s{seed}"


def point(rooms: int, folders: Sequence[Path], resamples: int) -> dict[str, Any]:
    """One number of rooms over its seeds' run folders: per metric the per-seed values and their mean
    (fractions), RR's bootstrap interval, the training minutes."""
    from dmm_align.metrics.report import read_metrics_json
    from dmm_align.tables import bootstrap_interval, find_runs
    from dmm_align.tasks import fit_seconds

    documents = [read_metrics_json(folder / "metrics.json") for folder in folders]
    summary: dict[str, Any] = {"rooms": rooms, "seeds": len(folders), "num_pairs": documents[0]["num_pairs"]}
    for name in (*METRICS, *DIAGNOSTICS):
        source = "overall" if name in METRICS else "diagnostics"
        values = [(document.get(source) or {}).get(name) for document in documents]
        finite = [float(value) for value in values if value is not None]
        summary[name] = {"per_seed": values, "mean": float(np.mean(finite)) if finite else None}
    runs = [run for folder in folders for run in find_runs(folder) if run.folder == folder]
    interval = bootstrap_interval(runs, "RR", resamples=resamples) if resamples > 0 else None
    summary["RR"]["interval"] = list(interval) if interval is not None else None
    seconds = [fit_seconds(folder) for folder in folders]
    summary["train_min"] = [None if s is None else round(s / 60, 1) for s in seconds]
    return summary


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}"


def markdown(records: list[dict[str, Any]]) -> str:
    lines = [
        "# Generalization against the number of training rooms",
        "",
        "Written by `benchmarks/rooms_curve.py` from its records (`rooms_curve.json`). Each preset is trained on",
        "N generated rooms and tested on test rooms that no run trained on (the same rooms for every N), every",
        "test pair, the protocol's RANSAC; no validation pass. Top-1: the fine stage's highest-scoring point is",
        "the GT point, over the candidate patch pairs' rows that have one; chance: a random point of the patch.",
        "Values are means over the seeds (in %); the RR interval is a 95 % bootstrap over the test pairs.",
    ]
    for record in records:
        lines += ["", f"## {record['preset']}, {record['steps']} steps, seeds {record['seeds']}", "",
                  f"`{record['command']}`", "",
                  f"Machine: {record['machine']}; commit {record['git_commit']}; {record['test_rooms']} test rooms, "
                  f"{record['points'][0]['num_pairs']} test pairs.", ""]
        rows = []
        for entry in record["points"]:
            interval = entry["RR"]["interval"]
            rr = _pct(entry["RR"]["mean"]) + (f" [{_pct(interval[0])}, {_pct(interval[1])}]" if interval else "")
            rows.append([str(entry["rooms"]), _pct(entry["PIR"]["mean"]), _pct(entry["fine_top1"]["mean"]),
                         _pct(entry["fine_top1_chance"]["mean"]), _pct(entry["IR"]["mean"]), _pct(entry["FMR"]["mean"]),
                         rr, " / ".join("n/a" if m is None else f"{m:.1f}" for m in entry["train_min"])])
        lines.append(markdown_table(["rooms", "PIR", "top-1", "top-1 chance", "IR", "FMR", "RR [95 %]",
                                     "train min"], rows))
    return "\n".join(lines) + "\n"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rooms", type=int, nargs="+", default=[4, 16, 64], help="training rooms per run")
    parser.add_argument("--most-rooms", type=int, help="training rooms generated (default: the largest --rooms; "
                        "the benchmark, and so the test rooms, depend on it)")
    parser.add_argument("--test-rooms", type=int, default=8, help="test rooms (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=3000, help="training steps per run (default: %(default)s)")
    parser.add_argument("--preset", default="matr_baseline", help="model preset (default: %(default)s)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (default: 0)")
    parser.add_argument("--jobs", type=int, default=2, help="runs at a time (default: %(default)s)")
    parser.add_argument("--resamples", type=int, default=10_000, help="bootstrap replicates (0: no interval)")
    parser.add_argument("--runs", type=Path, default=RUNS / "rooms_curve", help="run folders (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=OUT, help="record path without suffix (default: %(default)s)")
    add_allow_dirty(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    most_rooms = args.most_rooms or max(args.rooms)
    if min(args.rooms) < 1 or max(args.rooms) > most_rooms:
        raise SystemExit(f"error: --rooms must lie in [1, {most_rooms}] (--most-rooms), got {args.rooms}")
    if args.test_rooms < 1 or args.steps < 1 or args.jobs < 1:
        raise SystemExit("error: --test-rooms, --steps and --jobs must be >= 1")
    out: Path = args.out
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out PATH")
    started = time.perf_counter()
    rooms = sorted(set(args.rooms))
    folders = {(n, seed): run_folder(args.runs, args.preset, n, seed) for n in rooms for seed in args.seeds}
    jobs = {folder: train_overrides(args.preset, n, most_rooms, args.test_rooms, args.steps, seed, folder)
            for (n, seed), folder in folders.items() if not (folder / "metrics.json").is_file()}
    print(f"{len(jobs)} of {len(folders)} runs to train, {args.jobs} at a time", flush=True)
    failed = run_children("train", jobs, args.jobs, TRAIN_LOG, progress=True) if jobs else []
    if failed:
        raise SystemExit("error: runs failed; see " + ", ".join(str(folder / TRAIN_LOG) for folder in failed))
    points = [point(n, [folders[n, seed] for seed in args.seeds], args.resamples) for n in rooms]
    name = f"{args.preset} {args.steps} steps seeds {args.seeds}"
    record = {
        "name": name, "preset": args.preset, "steps": args.steps, "seeds": args.seeds, "most_rooms": most_rooms,
        "test_rooms": args.test_rooms, "points": points, "git_commit": commit, "machine": machine_info(),
        "seconds": round(time.perf_counter() - started, 1),
        "command": "python benchmarks/rooms_curve.py --rooms " + " ".join(map(str, rooms))
        + f" --most-rooms {most_rooms} --test-rooms {args.test_rooms} --steps {args.steps} --preset {args.preset}"
        + " --seeds " + " ".join(map(str, args.seeds)) + f" --jobs {args.jobs}",
    }
    records = append_record(out.with_suffix(".json"), record, replaces=lambda r: r["name"] == name)
    out.with_suffix(".md").write_text(markdown(records))
    for entry in points:
        print(f"{entry['rooms']} rooms: PIR {_pct(entry['PIR']['mean'])} %, top-1 {_pct(entry['fine_top1']['mean'])} % "
              f"(chance {_pct(entry['fine_top1_chance']['mean'])} %), IR {_pct(entry['IR']['mean'])} %, "
              f"RR {_pct(entry['RR']['mean'])} %")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
