"""``dmm-align demo``: the main job. Trains the demo budget from scratch, tests it, and tests its own coarse
stage with chance fine matches on the same pairs, then prints the two rows side by side."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from dmm_align.cli.evaluations import EVAL_LOG, run_evaluations

__all__ = ["add_parser", "run_demo", "demo_rows"]

_DESCRIPTION = """\
Trains the cpu-scale matcher with the strict doubly stochastic fine formulation from scratch on the embedded
synthetic benchmark (conf/experiment/demo.yaml), then, side by side, tests it on camera paths it never
trained on with the protocol's PnP-RANSAC and tests the same checkpoint with a random point of each
candidate patch per pixel (`fine_chance`: chance on its own coarse stage) on the same pairs, and prints both
rows: IR / FMR / RR / PIR and the model's RR over chance's. Writes RUN_DIR/demo.json; training is in
RUN_DIR, the two tests in RUN_DIR/test and RUN_DIR/chance. A finished RUN_DIR is neither trained nor tested
again (its stored results are printed): remove it, or give another --run-dir, to train again. Extra Hydra
overrides go to every command, e.g. `seed=1`.

  dmm-align demo
  dmm-align demo --run-dir outputs/demo-s1 seed=1
"""

METRICS = ("IR", "FMR", "RR", "PIR")


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "demo", help="train the demo budget, test it beside chance", description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--run-dir", type=Path, default=Path("outputs/demo"),
                        help="the run folder (default: %(default)s)")
    parser.add_argument("--experiment", default="demo",
                        help="the budget, conf/experiment/<name>.yaml (default: %(default)s)")
    parser.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="Hydra overrides for both runs")
    parser.set_defaults(func=run_demo)
    return parser


def _command(task: str, overrides: list[str]) -> list[str]:
    """``dmm-align <task> OVERRIDES`` as its own process (Hydra owns a process's config state)."""
    return [sys.executable, "-m", "dmm_align.cli.main", task, *overrides]


def _dmm_align(task: str, overrides: list[str]) -> int:
    return subprocess.run(_command(task, overrides), check=False).returncode


def _newer_than(results: Path, checkpoint: Path) -> bool:
    """Whether ``results`` exists and was written after ``checkpoint`` (so it tests those weights)."""
    return results.is_file() and checkpoint.is_file() and results.stat().st_mtime > checkpoint.stat().st_mtime


def _overall(run_dir: Path) -> dict[str, Any]:
    from dmm_align.metrics.report import read_metrics_json

    document = read_metrics_json(run_dir / "metrics.json")
    return {"num_pairs": document["num_pairs"], **{key: document["overall"].get(key) for key in METRICS}}


def demo_rows(model: dict[str, Any], chance: dict[str, Any]) -> list[list[str]]:
    """The printed table: a row per side, metrics in %, and the model's RR over chance's."""
    def cell(value: Any) -> str:
        return "-" if value is None else f"{100 * float(value):.1f}"

    ratio = "-" if not chance.get("RR") else f"{float(model['RR']) / float(chance['RR']):.1f}x"
    return [["model", *(cell(model.get(k)) for k in METRICS), ratio],
            ["chance", *(cell(chance.get(k)) for k in METRICS), ""]]


def run_demo(args: argparse.Namespace) -> int:
    run_dir: Path = args.run_dir
    common = [f"experiment={args.experiment}", *args.overrides]
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    test_dir, chance_dir = run_dir / "test", run_dir / "chance"
    started = time.perf_counter()
    if not _newer_than(test_dir / "metrics.json", checkpoint):
        # tested below, beside chance; a completed checkpoint is not trained again
        if _dmm_align("train", [*common, f"hydra.run.dir={run_dir}", "test_after_fit=false"]) != 0:
            print(f"dmm-align demo: training failed; its log is in {run_dir}", file=sys.stderr)
            return 1
    trained = time.perf_counter()
    jobs = {
        folder: [*common, f"ckpt_path={checkpoint}", *extra, f"hydra.run.dir={folder}"]
        for folder, extra in ((test_dir, []), (chance_dir, ["fine_chance=true"]))
        if not _newer_than(folder / "metrics.json", checkpoint)
    }
    if jobs:
        print(f"testing the model and chance side by side: {', '.join(str(f / EVAL_LOG) for f in jobs)}",
              flush=True)
    failed = run_evaluations(jobs, at_once=max(len(jobs), 1))
    for folder in failed:
        tail = (folder / EVAL_LOG).read_text(errors="replace").splitlines()[-15:]
        print(f"dmm-align demo: the evaluation in {folder} failed; the end of {folder / EVAL_LOG}:",
              *tail, sep="\n", file=sys.stderr)
    if failed:
        return 1
    finished = time.perf_counter()
    from dmm_align.tasks import fit_seconds

    model, chance = _overall(test_dir), _overall(chance_dir)
    record = {"experiment": args.experiment, "overrides": args.overrides, "model": model, "chance": chance,
              "fit_s": fit_seconds(run_dir), "train_s": trained - started, "test_and_chance_s": finished - trained,
              "total_s": finished - started}
    (run_dir / "demo.json").write_text(json.dumps(record, indent=2) + "\n")
    header = ["", *(f"{k} %" for k in METRICS), "RR / chance"]
    rows = demo_rows(model, chance)
    widths = [max(len(str(row[i])) for row in [header, *rows]) for i in range(len(header))]
    print(f"\n{model['num_pairs']} test pairs (camera paths never trained on); chance: the same checkpoint's "
          "coarse stage, a random point of the patch per pixel")
    for row in [header, *rows]:
        print("  ".join(str(value).rjust(width) for value, width in zip(row, widths)))
    print(f"{record['total_s'] / 60:.1f} min; {run_dir / 'demo.json'}")
    return 0
