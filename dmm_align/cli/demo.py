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

__all__ = ["add_parser", "run_demo", "demo_rows"]

_DESCRIPTION = """\
Trains the cpu-scale 2D3D-MATR-style matcher from scratch on the embedded synthetic benchmark
(conf/experiment/demo.yaml), tests it on test camera paths it never trained on with the protocol's
PnP-RANSAC, then tests the same checkpoint with a random point of each candidate patch per pixel
(`fine_chance`: chance on its own coarse stage) on the same pairs, and prints both rows: IR / FMR / RR / PIR
and the model's RR over chance's. Writes RUN_DIR/demo.json; the runs are in RUN_DIR (the model) and
RUN_DIR/chance. A finished RUN_DIR is not trained again (its stored results are printed): remove it, or
give another --run-dir, to train again. Extra Hydra overrides go to both commands, e.g. `seed=1`.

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


def _dmm_align(task: str, overrides: list[str]) -> int:
    """Runs ``dmm-align <task> OVERRIDES`` as its own process (Hydra owns a process's config state)."""
    command = [sys.executable, "-m", "dmm_align.cli.main", task, *overrides]
    return subprocess.run(command, check=False).returncode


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
    started = time.perf_counter()
    if _dmm_align("train", [*common, f"hydra.run.dir={run_dir}"]) != 0:
        print(f"dmm-align demo: training failed; its log is in {run_dir}", file=sys.stderr)
        return 1
    trained = time.perf_counter()
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    chance_dir = run_dir / "chance"
    chance_done = (chance_dir / "metrics.json").is_file() and (
        (chance_dir / "metrics.json").stat().st_mtime > checkpoint.stat().st_mtime)
    if not chance_done and _dmm_align(
        "eval", [*common, f"ckpt_path={checkpoint}", "fine_chance=true", f"hydra.run.dir={chance_dir}"]
    ) != 0:
        print(f"dmm-align demo: the chance evaluation failed; its log is in {chance_dir}", file=sys.stderr)
        return 1
    finished = time.perf_counter()
    from dmm_align.tasks import TIMING_FILE, fit_seconds

    model, chance = _overall(run_dir), _overall(chance_dir)
    timing = run_dir / TIMING_FILE
    test_s = json.loads(timing.read_text()).get("test_seconds") if timing.is_file() else None
    record = {"experiment": args.experiment, "overrides": args.overrides, "model": model, "chance": chance,
              "fit_s": fit_seconds(run_dir), "test_s": test_s, "train_and_test_s": trained - started,
              "chance_s": finished - trained, "total_s": finished - started}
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
