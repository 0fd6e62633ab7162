"""Test metrics against training steps: each milestone checkpoint of training runs tested on every test pair.

    python benchmarks/rr_vs_steps.py RUN_DIR [RUN_DIR ...] --name NAME [--jobs 2] [--trained-at COMMIT]
        [--set KEY=VALUE ...]

Each RUN_DIR is a ``dmm-align train`` folder (one per seed of one preset and budget) trained with milestone
checkpoints, ``callbacks=milestones`` (RUN_DIR/milestones/step-N.ckpt every 1000 steps), e.g.

    dmm-align train experiment=bench_redkitchen_long model=matr_baseline data=redkitchen \\
        data.raw_root=<the 7-Scenes redkitchen sample> callbacks=milestones seed=0 hydra.run.dir=RUN_DIR

Every milestone, the final step's included, is tested with ``dmm-align eval`` (the protocol's RANSAC) into
RUN_DIR/steps/step-N, ``--jobs`` evaluations at a time with the cores shared out; a finished evaluation is
not run again. The eval takes the run's own data overrides (RUN_DIR/.hydra/overrides.yaml: ``experiment``,
``data``, ``seed``, ``scale``, ``protocol``), then ``--set``'s (e.g. ``data.max_pairs.test=null``: every
test pair of a budget that tests on fewer); the model comes from the checkpoint.

Per step it records each seed's IR / FMR / RR / PIR, their mean and spread, a 95 % bootstrap interval of
the mean RR (test pairs resampled within scenes, the same draws for every seed), and what separates the
pairs RANSAC failed on from those it registered: their median PIR (coarse precision), IR (fine precision),
correspondence count and inlier count (IR x count). Appends to ``benchmarks/results/rr_vs_steps.json``
(a record per ``--name``, replacing that name's earlier one) and rewrites ``rr_vs_steps.md``.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.cli.evaluations import EVAL_LOG, run_evaluations  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "rr_vs_steps"
METRICS = ("IR", "FMR", "RR", "PIR")
EVAL_KEYS = ("experiment", "data", "seed", "scale", "protocol")
"""Override keys of a training run that its milestones' evaluations repeat (the test data and protocol)."""
MILESTONE = re.compile(r"step[=-](\d+)(?:-v\d+)?\.ckpt$")


def milestones(run_dir: Path) -> dict[int, Path]:
    """``{step: checkpoint}`` of RUN_DIR/milestones, by the step in each file name."""
    found = {}
    for path in sorted((run_dir / "milestones").glob("*.ckpt")):
        match = MILESTONE.search(path.name)
        if match:
            found[int(match.group(1))] = path
    return found


def eval_overrides(run_dir: Path) -> list[str]:
    """The run's Hydra overrides that fix its test data and protocol (see ``EVAL_KEYS``).

    Raises:
        SystemExit: RUN_DIR has no readable .hydra/overrides.yaml.
    """
    path = run_dir / ".hydra" / "overrides.yaml"
    try:
        overrides = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise SystemExit(f"error: {path}: cannot read the run's overrides ({error})") from None
    if not isinstance(overrides, list):
        raise SystemExit(f"error: {path}: expected a list of overrides")
    kept = []
    for override in overrides:
        key = str(override).split("=", 1)[0].lstrip("+~")
        if key.split(".", 1)[0] in EVAL_KEYS:
            kept.append(str(override))
    return kept


def step_folders(run_dir: Path) -> dict[int, Path]:
    """``{step: evaluation folder}`` of the run's milestones."""
    return {step: run_dir / "steps" / f"step-{step}" for step in milestones(run_dir)}


def _is_done(folder: Path, checkpoint: Path) -> bool:
    metrics = folder / "metrics.json"
    return metrics.is_file() and metrics.stat().st_mtime > checkpoint.stat().st_mtime


def pending_evaluations(run_dirs: Sequence[Path], extra: Sequence[str] = ()) -> dict[Path, list[str]]:
    """``{folder: dmm-align eval overrides}`` of each milestone not yet tested; ``extra``: overrides after the
    run's own."""
    commands = {}
    for run_dir in run_dirs:
        overrides = [*eval_overrides(run_dir), *extra]
        for step, checkpoint in milestones(run_dir).items():
            folder = run_dir / "steps" / f"step-{step}"
            if _is_done(folder, checkpoint):
                continue
            commands[folder] = [*overrides, f"ckpt_path='{checkpoint}'", f"hydra.run.dir={folder}", "logger=none",
                                "trainer.enable_progress_bar=false"]
    return commands


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def failure_profile(pairs: list[dict[str, Any]], rmse_m: float) -> dict[str, Any]:
    """Median PIR, IR, correspondences, inliers (IR x correspondences) and RMSE of the registered and the failed
    pairs (all seeds pooled), and how many failed pairs missed by less than the RMSE threshold again
    (``near_misses``: RMSE < 2 ``rmse_m``): which of coarse precision, fine precision, the count or the pose's
    precision separates them."""
    profile: dict[str, Any] = {}
    for side, keep in (("registered", True), ("failed", False)):
        rows = [row for row in pairs if bool(row["registered"]) == keep]
        with_ir = [row for row in rows if row.get("IR") is not None]
        rmse = [float(row["RMSE"]) for row in rows if row.get("RMSE") is not None]
        profile[side] = {
            "pairs": len(rows),
            "PIR": _median([float(row["PIR"]) for row in rows if row.get("PIR") is not None]),
            "IR": _median([float(row["IR"]) for row in with_ir]),
            "correspondences": _median([float(row["correspondences"]) for row in rows]),
            "inliers": _median([float(row["IR"]) * float(row["correspondences"]) for row in with_ir]),
            "RMSE": _median(rmse),
        }
    failed_rmse = [float(row["RMSE"]) for row in pairs if not row["registered"] and row.get("RMSE") is not None]
    profile["failed"]["near_misses"] = sum(value < 2 * rmse_m for value in failed_rmse)
    return profile


def step_summary(step: int, folders: Sequence[Path], resamples: int) -> dict[str, Any]:
    """One step's metrics over the seeds' folders (fractions)."""
    from dmm_align.metrics.report import iter_pairs_jsonl, read_metrics_json
    from dmm_align.tables import bootstrap_interval, find_runs

    per_seed = {metric: [] for metric in METRICS}
    pairs: list[dict[str, Any]] = []
    runs = []
    thresholds = set()
    for folder in folders:
        document = read_metrics_json(folder / "metrics.json")
        thresholds.add(float(document["thresholds"]["rmse_m"]))
        for metric in METRICS:
            per_seed[metric].append(document["overall"].get(metric))
        pairs.extend(row for _, row in iter_pairs_jsonl(folder / document["pairs"]))
        runs.extend(run for run in find_runs(folder) if run.folder == folder)
    summary: dict[str, Any] = {"step": step, "seeds": len(folders), "num_pairs": len(pairs) // max(len(folders), 1)}
    for metric, values in per_seed.items():
        finite = [float(v) for v in values if v is not None]
        summary[metric] = {"per_seed": values, "mean": float(np.mean(finite)) if finite else None,
                           "std": float(np.std(finite, ddof=1)) if len(finite) > 1 else None}
    interval = bootstrap_interval(runs, "RR", resamples=resamples) if resamples > 0 else None
    summary["RR"]["interval"] = list(interval) if interval is not None else None
    if len(thresholds) != 1:
        raise SystemExit(f"error: step {step}: the seeds' tests used different RMSE thresholds {sorted(thresholds)}")
    summary["profile"] = failure_profile(pairs, thresholds.pop())
    return summary


def curve(run_dirs: Sequence[Path], resamples: int) -> list[dict[str, Any]]:
    """The per-step summaries over the steps every run has tested."""
    per_run = [{step: folder for step, folder in step_folders(run_dir).items() if (folder / "metrics.json").is_file()}
               for run_dir in run_dirs]
    steps = sorted(set.intersection(*(set(folders) for folders in per_run)))
    return [step_summary(step, [folders[step] for folders in per_run], resamples) for step in steps]


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _number(value: float | None, digits: int = 0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(records: list[dict[str, Any]]) -> str:
    parts = ["# Test metrics against training steps", "",
             "Written by `benchmarks/rr_vs_steps.py` from `rr_vs_steps.json`; do not edit. Each milestone "
             "checkpoint tested on every test pair with the protocol's RANSAC. IR, FMR, RR, PIR in % (mean over "
             "seeds, per seed in brackets); the RR interval is a 95 % bootstrap over the test pairs (within "
             "scenes, the same draws for every seed). Failed vs registered: medians over the pairs of all seeds.",
             ""]
    for record in records:
        parts += [f"## {record['name']}", "",
                  f"Seeds {', '.join(map(str, record['seeds']))}; {record['num_pairs']} test pairs per seed; "
                  f"trained at {record.get('trained_at') or 'an unrecorded commit'}, evaluated at "
                  f"{record['git_commit']}; {record['machine']}.", "",
                  f"`{record['command']}`", ""]
        rows = []
        for step in record["steps"]:
            rr = step["RR"]
            seeds = " / ".join(_pct(v) for v in rr["per_seed"])
            interval = rr.get("interval")
            rows.append([str(step["step"]), _pct(step["IR"]["mean"]), _pct(step["FMR"]["mean"]),
                         f"{_pct(rr['mean'])} ({seeds})",
                         "-" if interval is None else f"[{_pct(interval[0])}, {_pct(interval[1])}]",
                         _pct(step["PIR"]["mean"])])
        parts += [markdown_table(["step", "IR", "FMR", "RR (per seed)", "RR 95 %", "PIR"], rows), ""]
        rows = []
        for step in record["steps"]:
            for side in ("registered", "failed"):
                p = step["profile"][side]
                rows.append([str(step["step"]), side, str(p["pairs"]), _pct(p["PIR"]), _pct(p["IR"]),
                             _number(p["correspondences"]), _number(p["inliers"]), _number(p["RMSE"], 3),
                             str(p.get("near_misses", ""))])
        parts += ["What separates the failed pairs (medians; near misses: failed pairs with RMSE under twice the "
                  "threshold):", "",
                  markdown_table(["step", "side", "pairs", "PIR", "IR", "correspondences", "inliers", "RMSE m",
                                  "near misses"], rows), ""]
    return "\n".join(parts).rstrip() + "\n"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR", help="training run folders, one per seed")
    parser.add_argument("--name", required=True, help="the record's name, e.g. 'redkitchen matr_baseline'")
    parser.add_argument("--jobs", type=int, default=2, help="evaluations at a time (default: %(default)s)")
    parser.add_argument("--resamples", type=int, default=10_000, help="bootstrap replicates (0: no interval)")
    parser.add_argument("--trained-at", help="the commit the runs were trained at (recorded beside them)")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides of every evaluation after the run's own, e.g. data.max_pairs.test=null")
    parser.add_argument("--out", type=Path, default=OUT, help="record path without suffix (default: %(default)s)")
    add_allow_dirty(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    out: Path = args.out
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out PATH")
    for run_dir in args.runs:
        if not run_dir.is_dir():
            raise SystemExit(f"error: {run_dir}: no such run folder")
        if not milestones(run_dir):
            raise SystemExit(f"error: {run_dir}: no milestone checkpoints (train it with callbacks=milestones)")
    if args.jobs < 1:
        raise SystemExit(f"error: --jobs must be >= 1, got {args.jobs}")
    started = time.perf_counter()
    for override in args.overrides:
        if "=" not in override:
            raise SystemExit(f"error: --set {override!r}: expected KEY=VALUE")
    commands = pending_evaluations(args.runs, args.overrides)
    print(f"{len(commands)} milestone evaluations to run, {args.jobs} at a time", flush=True)
    failed = run_evaluations(commands, args.jobs, progress=True)
    if failed:
        raise SystemExit("error: evaluations failed; see " + ", ".join(str(folder / EVAL_LOG) for folder in failed))
    steps = curve(args.runs, args.resamples)
    if not steps:
        raise SystemExit("error: the runs have no step in common with test metrics")
    seeds = sorted({int(run["seed"]) for run in (yaml.safe_load((r / "config.yaml").read_text()) for r in args.runs)})
    record = {
        "name": args.name, "runs": [str(r) for r in args.runs], "seeds": seeds, "overrides": args.overrides,
        "num_pairs": steps[-1]["num_pairs"], "steps": steps, "trained_at": args.trained_at,
        "git_commit": commit, "machine": machine_info(), "seconds": round(time.perf_counter() - started, 1),
        "command": "python benchmarks/rr_vs_steps.py " + " ".join(
            [*map(str, args.runs), "--name", f"'{args.name}'", "--jobs", str(args.jobs)]
            + (["--trained-at", args.trained_at] if args.trained_at else [])
            + (["--set", *args.overrides] if args.overrides else [])),
    }
    records = append_record(out.with_suffix(".json"), record, replaces=lambda r: r["name"] == args.name)
    out.with_suffix(".md").write_text(markdown(records))
    for step in steps:
        print(f"step {step['step']}: RR {_pct(step['RR']['mean'])} % "
              f"({' / '.join(_pct(v) for v in step['RR']['per_seed'])})")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
