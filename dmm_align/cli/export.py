"""``dmm-align export``: an inference checkpoint without the training-only branches (the teacher)."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "run_export"]

_DESCRIPTION = """\
Writes an inference checkpoint: the trained checkpoint's weights and config without the training-only
teacher (its weights dropped, model.teacher set to none) and without optimizer or trainer state. Evaluation
gives the same numbers from either file; `dmm-align eval ckpt_path=OUT.ckpt` and `dmm-align register --ckpt
OUT.ckpt` read it. The input is read without running code from it (weights_only).

  dmm-align export runs/my_run/checkpoints/last.ckpt --out my_model.ckpt
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "export", help="an inference checkpoint without training-only branches", description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("ckpt", type=Path, metavar="CKPT", help="a trained dmm-align checkpoint")
    parser.add_argument("--out", type=Path, required=True, metavar="OUT.ckpt", help="where to write it")
    parser.set_defaults(func=run_export)
    return parser


def run_export(args: argparse.Namespace) -> int:
    import torch

    from dmm_align.checkpoints import CheckpointError, inference_checkpoint, read_checkpoint

    if args.out.resolve() == args.ckpt.resolve():
        print(f"dmm-align export: --out {args.out} is the input checkpoint; write it elsewhere")
        return 2
    try:
        exported = inference_checkpoint(read_checkpoint(args.ckpt), args.ckpt)
    except (CheckpointError, OSError) as error:
        print(f"dmm-align export: {error}")
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # atomically: a crash leaves no half-written file under the output name
    fd, tmp = tempfile.mkstemp(dir=args.out.parent, prefix=f".{args.out.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(exported, tmp)
        os.replace(tmp, args.out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    size = args.out.stat().st_size / 2**20
    print(f"wrote {args.out} ({len(exported['state_dict'])} tensors, {size:.1f} MiB; no teacher)")
    return 0
