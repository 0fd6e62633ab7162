"""Training time of a budget, the final test excluded: presets x loader variants, each trained from scratch.

    python benchmarks/fit_time.py [--presets matr_baseline strict_ds] [--steps 300] [--threads 2]
        [--variants in_step loader] [--experiment bench_synthetic_seen_hour] [--with-test] [KEY=VALUE ...]
    python benchmarks/fit_time.py --tables-only     # the table again from the records

Per preset and variant, runs ``dmm-align train experiment=EXPERIMENT model=PRESET trainer.max_steps=STEPS``
without validation and without the final test (``--with-test``: with it, after the fit and not timed), in a
fresh folder under ``benchmarks/runs/fit_time`` named by preset, variant, steps and the extra overrides, one run
at a time (``OMP_NUM_THREADS=--threads``), and reads the fit time the run wrote (``timing.json``). The
variants are how the data loader runs beside the step:

- ``in_step``: no loader worker; the step loads its pair and builds the point graph itself (the default);
- ``loader``: one loader worker that loads the pair and builds the point graph (``data.num_workers=1
  data.pyramid_in_loader=true``) while the step computes.

Records seconds per step (the fit time over the steps, the calibration of the neighbour caps and the first
steps included), the projected time of 3000 steps and the machine's speed before and after the run (median
float32 matrix-product rate, :func:`machine_speed`) into ``benchmarks/results/fit_time.{json,md}`` (a record per
preset, variant, steps and commit). Time it on a machine doing nothing else.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT, add_allow_dirty, append_record, machine_info, markdown_table, matmul_rate, require_committed_code,
)

OUT = ROOT / "benchmarks" / "results" / "fit_time"
RUNS = ROOT / "benchmarks" / "runs" / "fit_time"
VARIANTS: dict[str, list[str]] = {
    "in_step": [],
    "loader": ["data.num_workers=1", "data.pyramid_in_loader=true"],
}
"""Variant -> the overrides that make it."""
NO_VALIDATION = ["trainer.val_check_interval=1000000", "trainer.check_val_every_n_epoch=null",
                 "trainer.limit_val_batches=0", "test_after_fit=false", "logger=none"]


def train_command(preset: str, variant: str, steps: int, experiment: str, run_dir: Path,
                  extra: list[str], with_test: bool = False) -> list[str]:
    skipped = [o for o in NO_VALIDATION if not (with_test and o.startswith("test_after_fit="))]
    return [sys.executable, "-m", "dmm_align.cli.main", "train", f"experiment={experiment}", f"model={preset}",
            f"trainer.max_steps={steps}", *skipped, *VARIANTS[variant], *extra, f"hydra.run.dir={run_dir}"]


def run_name(preset: str, variant: str, steps: int, extra: list[str]) -> str:
    """The run folder's name: preset, variant, steps and the extra overrides (the data root left out)."""
    slug = "-".join(re.sub(r"[^A-Za-z0-9_.]+", "_", o) for o in extra if not o.startswith("data.raw_root="))
    return "-".join([preset, variant, str(steps), *([slug] if slug else [])])


def time_run(preset: str, variant: str, steps: int, experiment: str, threads: int, extra: list[str],
             runs: Path = RUNS, with_test: bool = False) -> dict[str, Any]:
    """One training from scratch; its fit time (``timing.json``), the wall time of the whole command and, with
    ``with_test``, the final test's overall metrics (its time is not in the fit time)."""
    from dmm_align.metrics.report import read_metrics_json
    from dmm_align.tasks import fit_seconds

    run_dir = runs / run_name(preset, variant, steps, extra)
    if run_dir.exists():
        shutil.rmtree(run_dir)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    command = train_command(preset, variant, steps, experiment, run_dir, extra, with_test)
    rate_before = machine_speed(threads)
    started = time.perf_counter()
    code = subprocess.run(command, env=env, check=False).returncode
    wall = time.perf_counter() - started
    rate_after = machine_speed(threads)
    if code != 0:
        raise SystemExit(f"error: training {preset} ({variant}) exited with {code}; see {run_dir}")
    fit = fit_seconds(run_dir)
    if fit is None:
        raise SystemExit(f"error: {run_dir}: the run wrote no timing.json")
    record = {"preset": preset, "variant": variant, "steps": steps, "experiment": experiment, "overrides": extra,
              "threads": threads, "fit_s": fit, "s_per_step": fit / steps, "projected_3000_min": fit / steps * 3000 / 60,
              "wall_s": round(wall, 1), "run_dir": str(run_dir),
              "matmul_gflops": [round(rate_before / 1e9, 1), round(rate_after / 1e9, 1)]}
    if with_test:
        metrics = read_metrics_json(run_dir / "metrics.json")
        record["test"] = {key: metrics["overall"][key] for key in ("IR", "FMR", "RR", "PIR")}
        record["test_pairs"] = metrics.get("num_pairs")
    return record


def machine_speed(threads: int) -> float:
    """How fast the shared machine runs now: the median float32 rate of 1024^2 matrix products (FLOP/s),
    measured before and after each run (about a second each), so that runs made hours apart can be read
    side by side: the same code's step time moves with it."""
    return matmul_rate(threads, repeats=60, reduce=statistics.median)


def _speed(record: dict[str, Any]) -> str:
    """The record's matrix-product rates before / after the run, '-' for a record without them."""
    rates = record.get("matmul_gflops")
    return "-" if not rates else f"{rates[0]:.0f} / {rates[1]:.0f}"


def _budget(record: dict[str, Any]) -> str:
    """The record's experiment and its extra overrides, the data root left out (a path of this machine)."""
    extra = [o for o in record.get("overrides", []) if not o.startswith("data.raw_root=")]
    return " ".join([f"`{record.get('experiment', '?')}`", *(f"`{o}`" for o in extra)])


def _test(record: dict[str, Any]) -> str:
    """The final test's IR and RR of a ``--with-test`` record, '-' for a timing-only one."""
    test = record.get("test")
    if not test:
        return "-"
    return f"{100 * test['IR']:.1f} / {100 * test['RR']:.1f} ({record.get('test_pairs', '?')})"


def markdown(records: list[dict[str, Any]]) -> str:
    rows = [[r["preset"], _budget(r), r["variant"], str(r["steps"]), f"{r['fit_s']:.0f}",
             f"{1000 * r['s_per_step']:.0f}", f"{r['projected_3000_min']:.1f}", _test(r), _speed(r), r["git_commit"], r["machine"]]
            for r in records]
    return "\n".join([
        "# Training time per step", "",
        "Written by `benchmarks/fit_time.py` from `fit_time.json`; do not edit. Each row one training from "
        "scratch on its own on the machine, without validation and the final test; ms per step is the fit time "
        "over the steps (the neighbour-cap calibration and the first steps included), the 3000-step time its "
        "projection (a measurement at 3000 steps); `--with-test` runs keep their final test, after the fit and "
        "not timed. `in_step`: the step loads its pair and builds the point graph; `loader`: one loader worker "
        "does both beside the step. The machine is shared and its speed moves by half within an hour: each run "
        "measures the median float32 1024 x 1024 matrix-product rate before and after itself (`machine_speed`); "
        "compare step times at like rates.", "",
        markdown_table(["preset", "budget", "variant", "steps", "fit s", "ms / step", "3000 steps, min",
                        "test IR / RR % (pairs)", "matmul GFLOP/s before / after", "commit", "machine"], rows),
        "", f"`{records[-1]['command']}`" if records else "", "",
    ]).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["matr_baseline", "strict_ds"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--steps", type=int, default=300, help="training steps per run (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="OMP_NUM_THREADS of each run (default: %(default)s)")
    parser.add_argument("--experiment", default="bench_synthetic_seen_hour",
                        help="the budget's experiment (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=OUT, help="record path without suffix (default: %(default)s)")
    parser.add_argument("--with-test", action="store_true",
                        help="keep each run's final test (after the fit, not timed) and record its IR / FMR / RR / PIR")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="extra Hydra overrides for every run")
    parser.add_argument("--tables-only", action="store_true",
                        help="rewrite the Markdown table from the JSON records without timing anything")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    out: Path = args.out
    if args.tables_only:
        records = json.loads(out.with_suffix(".json").read_text()) if out.with_suffix(".json").is_file() else []
        out.with_suffix(".md").write_text(markdown(records))
        print(f"wrote {out.with_suffix('.md')} ({len(records)} records)")
        return 0
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out PATH")
    command = " ".join(["python benchmarks/fit_time.py", "--presets", *args.presets, "--variants", *args.variants,
                        "--steps", str(args.steps), "--threads", str(args.threads), "--experiment", args.experiment,
                        *(["--with-test"] if args.with_test else []), *args.overrides])
    records: list[dict[str, Any]] = []
    for preset in args.presets:
        for variant in args.variants:
            record = {**time_run(preset, variant, args.steps, args.experiment, args.threads, args.overrides,
                                 with_test=args.with_test),
                      "git_commit": commit, "machine": machine_info(), "command": command}
            records = append_record(out.with_suffix(".json"), record, replaces=lambda r, rec=record: all(
                r.get(k) == rec[k] for k in ("preset", "variant", "steps", "experiment", "overrides", "git_commit")))
            out.with_suffix(".md").write_text(markdown(records))
            print(f"{preset} {variant}: {1000 * record['s_per_step']:.0f} ms/step over {args.steps} steps "
                  f"(3000 steps: {record['projected_3000_min']:.1f} min)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
