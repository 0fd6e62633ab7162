"""``dmm-align sweep``: a paper table's rows x seeds as training runs; ``dmm-align sweep-job``: one of them."""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "main", "parse_sweep_args", "sweep_job_entry"]

log = logging.getLogger("dmm_align.sweep")

_DESCRIPTION = """\
Trains every row of one of the paper's tables (ablations/tables/table<N>.yaml) for each seed, each run
`dmm-align train ablation=<row> seed=<k> <your overrides>` in its own process and its own run folder
SWEEP_DIR/<row>/seed<k>, so that `dmm-align tables SWEEP_DIR --table N` renders the table afterwards. Rows
quoted from other methods (and rows marked built: false) are left out.

  dmm-align sweep table4 data=redkitchen experiment=bench_redkitchen_hour seeds=0,1 jobs=2
  dmm-align sweep table5 data=redkitchen seeds=0,1,2 rows=t5_offset3d,full --dry-run
  dmm-align sweep 4 seeds=0 launcher=submitit_slurm launcher.partition=gpu launcher.timeout_min=1440 \\
      launcher.gpus_per_node=1 trainer=gpu data=7scenes

TABLE is table4, 4 or a spec file. The sweep's own settings are KEY=VALUE words; every other word is a train
override given to each run (data=, experiment=, scale=, trainer.max_steps=, ...):
  seeds=0,1          the seeds of every row (default 0)
  rows=A,B           only these rows (ablation names) of the table
  jobs=N             runs at once on this machine (default 1; N > 1 picks the joblib launcher)
  threads=T          OMP/MKL threads per run (default: the cores over the runs at once)
  launcher=NAME      basic (default: one after another), joblib (parallel local processes),
                     submitit_local (submitit's local executor), submitit_slurm (one SLURM job per run)
  launcher.KEY=V     a setting of the launcher (hydra.launcher.KEY: partition, timeout_min, gpus_per_node,
                     mem_gb, ...; submitit_local hides GPUs unless launcher.gpus_per_node=1)
  sweep_dir=DIR      the sweep folder (default <paths.output_dir>/sweeps/table<N>: outputs/sweeps/table4)

Re-running the same command skips what is done and continues the rest. Each run folder's sweep_job.json
holds the fingerprint of its composed config and the code's git commit (with -dirty for uncommitted code in
dmm_align/, conf/, ablations/): a folder whose training finished with both unchanged is skipped; one with a
checkpoint is resumed from it; one whose config or commit changed is stale: moved aside to
<run folder>.stale-<UTC time> (never deleted) and trained anew. --dry-run shows each run's status and
command without running anything.

Each run's output goes to SWEEP_DIR/<row>/seed<k>/sweep.log. A failed run does not stop the others: its
exit code and last log lines go to SWEEP_DIR/sweep_status.json (and error.txt in its folder) and the summary.

Exit codes: 0 when every run finished; 1 when a run failed or did not finish; 2 on a bad request (unknown
table or row, an override the sweep sets itself: seed=, ablation=, hydra.*).
"""

_HELP = "a paper table's rows x seeds as training runs (`dmm-align sweep table4 data=redkitchen seeds=0,1`)"
_KEYS = ("seeds", "rows", "jobs", "threads", "launcher", "sweep_dir")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Lists ``sweep`` among the ``dmm-align`` commands (:func:`main` parses its arguments)."""
    return subparsers.add_parser("sweep", help=_HELP, add_help=False)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dmm-align sweep", description=_DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("table", metavar="TABLE", help="table4, 4, or the path of a table spec YAML")
    parser.add_argument("words", nargs="*", metavar="KEY=VALUE",
                        help="the sweep's settings (above) and train overrides")
    parser.add_argument("--dry-run", action="store_true", help="print each run's status and command; run nothing")
    return parser


def _ints(key: str, text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"{key}= takes integers separated by commas, got {text!r}") from None
    if not values:
        raise ValueError(f"{key}= needs at least one value")
    return values


def parse_sweep_args(words: Sequence[str]) -> tuple[dict[str, Any], list[str], list[str]]:
    """Splits the words after TABLE into the sweep's settings, the launcher's and the train overrides.

    Returns:
        ``(settings, launcher_overrides, train_overrides)``; settings has every key of ``_KEYS`` (None when
        not given; seeds as a list of ints, rows as a list of names, jobs and threads as ints).

    Raises:
        ValueError: a setting with a bad value (the message names it).
    """
    settings: dict[str, Any] = dict.fromkeys(_KEYS)
    launcher, train = [], []
    for word in words:
        key, sep, value = word.partition("=")
        if sep and key in _KEYS:
            if key == "seeds":
                settings[key] = _ints(key, value)
            elif key in ("jobs", "threads"):
                if not value.strip().isdigit() or int(value) < 1:
                    raise ValueError(f"{key}= takes one integer >= 1, got {value!r}")
                settings[key] = int(value)
            elif key == "rows":
                settings[key] = [name.strip() for name in value.split(",") if name.strip()]
            else:
                settings[key] = value
        elif sep and key.startswith("launcher."):
            launcher.append(word[len("launcher."):])
        else:
            train.append(word)
    return settings, launcher, train


def _summary(results: Sequence[Any], sweep_dir: Path, table: int) -> str:
    lines = [f"{'row':<26} {'seed':>4}  {'before':<9} {'result':<12} {'wall':>8}"]
    for r in results:
        wall = "" if r.wall_s is None else f"{r.wall_s:.0f} s"
        result = r.status if r.exit_code in (None, 0) else f"{r.status} ({r.exit_code})"
        lines.append(f"{r.row:<26} {r.seed:>4}  {r.before:<9} {result:<12} {wall:>8}")
    failed = [r for r in results if r.status in ("failed", "unfinished")]
    if failed:
        lines.append(f"\n{len(failed)} run(s) failed or did not finish (run the same command again to retry):")
        for r in failed:
            code = "" if r.exit_code is None else f" (exit code {r.exit_code})"
            lines.append(f"- {r.row} seed {r.seed}{code}: {Path(r.run_dir) / 'sweep.log'}")
            lines += [f"    {line}" for line in (r.error_tail or "").splitlines()[-8:]]
    lines.append(f"\nStatus of every run: {sweep_dir / 'sweep_status.json'}")
    lines.append(f"Render the table: dmm-align tables {shlex.quote(str(sweep_dir))} --table {table}")
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    """``dmm-align sweep TABLE [KEY=VALUE ...] [--dry-run]``; returns the exit code."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from dmm_align import sweep
    from dmm_align.tables import TablesError

    args = _parser().parse_intermixed_args(list(argv))
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="[sweep] %(message)s", stream=sys.stderr)
    try:
        settings, launcher_overrides, overrides = parse_sweep_args(args.words)
        spec = sweep.load_spec(args.table)
        jobs_at_once = settings["jobs"] or 1
        launcher = settings["launcher"] or ("joblib" if jobs_at_once > 1 else "basic")
        if launcher not in sweep.LAUNCHERS:
            raise sweep.SweepError(f"unknown launcher {launcher!r}; launchers: {', '.join(sweep.LAUNCHERS)}")
        if launcher == "basic" and jobs_at_once > 1:
            raise sweep.SweepError("launcher=basic runs one job after another; for jobs=N use launcher=joblib "
                                   "(the default with jobs=N) or submitit_local")
        sweep.check_overrides(overrides)
        sweep_dir = (Path(settings["sweep_dir"]) if settings["sweep_dir"]
                     else sweep.default_sweep_dir(spec.number, overrides))
        jobs = sweep.plan_sweep(spec.path, settings["seeds"] or [0], overrides, sweep_dir, settings["rows"])
        if not jobs:
            raise sweep.SweepError(f"table {spec.number} has no rows to run")
        results = sweep.run_sweep(jobs, sweep_dir.absolute(), spec, launcher, jobs_at_once, settings["threads"],
                                  launcher_overrides, dry_run=args.dry_run)
    # SweepError and TablesError are ValueErrors; Hydra's name the override that does not compose
    except (TablesError, ValueError, HydraException, OmegaConfBaseException) as error:
        print(f"dmm-align sweep: {error}", file=sys.stderr)
        return 2
    if args.dry_run:
        return 0
    print(_summary(results, sweep_dir.absolute(), spec.number))
    return 1 if any(r.status in ("failed", "unfinished") for r in results) else 0


def _sweep_job(cfg: Any) -> int:
    """One Hydra job of ``dmm-align sweep-job``: job ``cfg.job`` of plan ``cfg.plan``; returns its exit code.

    Module-level so that the joblib and submitit launchers can pickle it by reference.
    """
    from dmm_align.sweep import run_planned_job

    return run_planned_job(Path(str(cfg.plan)), int(cfg.job))


def sweep_job_entry() -> None:
    """``dmm-align sweep-job``: the Hydra app (``conf/sweep_job.yaml``) a sweep's launcher runs."""
    import hydra

    from dmm_align.paths import CONF_DIR

    hydra.main(config_path=str(CONF_DIR), config_name="sweep_job", version_base="1.3")(_sweep_job)()
