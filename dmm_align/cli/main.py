"""``dmm-align``: one console script with subcommands.

``train`` and ``eval`` take Hydra overrides (``key=value``, ``group=option``, ``-m`` for multirun);
the other subcommands take ordinary options. ``dmm-align <command> --help`` explains each.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["main", "build_parser"]

_DESCRIPTION = """\
DMM-Align: closed-loop 2D-3D registration (image + point cloud + intrinsics -> camera pose).

Commands:
  demo        the main job: train the demo budget from scratch, test it beside chance (`dmm-align demo`)
  train       train a model (Hydra overrides, e.g. `dmm-align train data=redkitchen model=matr_baseline`)
  eval        evaluate a model or checkpoint (e.g. `dmm-align eval model=oracle data=synthetic`)
  components  list the registered components per axis and their config options
  prepare     build a pair index from raw frames (e.g. `dmm-align prepare 7scenes --root RAW --out DIR`)
  register    the camera pose of your own image in your own cloud (e.g. `dmm-align register --image IMG
              --cloud CLOUD.ply --intrinsics K.txt --ckpt MODEL.ckpt`)
  export      an inference checkpoint without the training-only teacher (`dmm-align export CKPT --out OUT`)
  tables      the paper's Tables 1-6 from a sweep's run folders (`dmm-align tables SWEEP_DIR --table 5`)
  figure      the paper's Figures 1, 3, 4 as PNG + PDF (`dmm-align figure occlusion RUN_DIR --out fig4`)
  sweep       a table's rows x seeds as training runs, skipping finished ones and resuming killed ones
              (`dmm-align sweep table4 data=redkitchen experiment=bench_redkitchen_hour seeds=0,1 jobs=2`)
  sweep-job   one run of a sweep's plan (started by `dmm-align sweep` through a Hydra launcher)

`dmm-align train --help` and `dmm-align eval --help` list the config groups and their options.
Each run writes into its Hydra run folder (move it with hydra.run.dir=...): config.yaml, metrics.json,
metrics.md, checkpoints/last.ckpt and the offline wandb run.
"""


def _hydra_command(name: str) -> None:
    from dmm_align.cli.run import hydra_entry

    hydra_entry(name)


def _components(args: argparse.Namespace) -> int:
    from dmm_align.cli.components import print_components

    return print_components(args.axis)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dmm-align", description=_DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    sub.add_parser("train", help="train a model (Hydra overrides)", add_help=False)
    sub.add_parser("eval", help="evaluate a model or checkpoint (Hydra overrides)", add_help=False)
    components = sub.add_parser("components", help="list registered components per axis")
    components.add_argument("axis", nargs="?", help="show only this axis")
    components.set_defaults(func=_components)
    from dmm_align.cli import demo

    demo.add_parser(sub)
    from dmm_align.cli import prepare

    prepare.add_parser(sub)
    from dmm_align.cli import register

    register.add_parser(sub)
    from dmm_align.cli import export

    export.add_parser(sub)
    from dmm_align.cli import tables

    tables.add_parser(sub)
    from dmm_align.cli import figures

    figures.add_parser(sub)
    from dmm_align.cli import sweep

    sweep.add_parser(sub)
    sub.add_parser("sweep-job", help="one run of a sweep's plan (Hydra overrides; started by `dmm-align sweep`)",
                   add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("train", "eval"):
        command = argv[0]
        sys.argv = [f"dmm-align {command}", *argv[1:]]
        _hydra_command(command)
        return 0
    if argv and argv[0] == "sweep":  # its own parser: settings and train overrides are mixed KEY=VALUE words
        from dmm_align.cli.sweep import main as sweep_main

        return sweep_main(argv[1:])
    if argv and argv[0] == "sweep-job":
        from dmm_align.cli.sweep import sweep_job_entry

        sys.argv = ["dmm-align sweep-job", *argv[1:]]
        sweep_job_entry()
        return 0
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
