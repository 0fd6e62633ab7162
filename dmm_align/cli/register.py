"""``dmm-align register``: the camera pose of one image in one point cloud, with a trained checkpoint."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

from dmm_align.data.errors import DataError

__all__ = ["add_parser", "run_register", "EXIT_BAD_INPUT"]

EXIT_BAD_INPUT = 2

_DESCRIPTION = """\
Estimate the camera pose of IMG in CLOUD with a trained checkpoint: no query depth or ground truth needed.

The image and the cloud are preprocessed as the checkpoint's training data (its stored config): the image
resized to the training input size (grayscale or RGB, normalized by the data pipeline's code); the cloud
voxel-downsampled at the training fragments' voxel size (data.pairs.voxel_size, 2.5 cm; a cloud already at
that resolution is used as given) and capped at the training point cap (--max-points to change it).
Warnings on stderr flag a cloud whose extent or density is far from the training clouds', an image of
another aspect ratio, or a principal point outside the image.

Prints the 4x4 cloud-to-camera transform (x_cam = R x_cloud + t), the quaternion (w, x, y, z) and
translation, the RANSAC inliers and their ratio, and the confidence: P(registered | inliers), read from
CKPT.calibration.json when present (written by scripts/calibrate_register.py), else "uncalibrated".

Inputs: IMG any image OpenCV reads (png, jpg, ...); CLOUD .ply, .pcd or .npy (N x 3, metres); K.txt a
3x3 camera matrix (whitespace separated) or four numbers "fx fy cx cy", at the image's own resolution.

Exit codes: 0 when the command ran, also when the registration failed (fewer than 4 correspondences,
RANSAC found no pose: it prints "success: false"); 2 on bad input ("error: <file>: <problem>").
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Registers ``register`` on the ``dmm-align`` subcommand parsers."""
    parser = subparsers.add_parser(
        "register",
        help="the camera pose of an image in a point cloud (a trained checkpoint; no GT needed)",
        description=_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--image", type=Path, required=True, metavar="IMG", help="query image")
    parser.add_argument("--cloud", type=Path, required=True, metavar="CLOUD", help="point cloud (.ply, .pcd, .npy)")
    parser.add_argument("--intrinsics", type=Path, required=True, metavar="K.txt",
                        help="3x3 camera matrix, or 'fx fy cx cy', at the image's resolution")
    parser.add_argument("--ckpt", type=Path, required=True, metavar="MODEL.ckpt", help="dmm-align checkpoint")
    parser.add_argument("--viz", type=Path, metavar="OUT.png",
                        help="draw the correspondences over the image (RANSAC inliers green, others red)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (for scripts)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="where the network runs (default auto: cuda when available)")
    parser.add_argument("--max-points", type=int, metavar="N", help="cap on the cloud's points (default: the training cap)")
    parser.add_argument("--calibration", type=Path, metavar="JSON",
                        help="calibration file (default: CKPT.calibration.json when present)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random point cap (default 0)")
    parser.set_defaults(func=run_register)
    return parser


def _format_matrix(matrix: Any) -> str:
    return "\n".join("  [" + "  ".join(f"{value: .6f}" for value in row) + " ]" for row in matrix)


def _text(result: Any, ckpt: Path) -> str:
    lines = []
    if result.success:
        lines.append("success: true")
    else:
        reason = ("fewer than 4 correspondences" if result.num_correspondences < 4
                  else "RANSAC found no pose")
        lines.append(f"success: false (registration failed: {reason}; {result.num_correspondences} correspondences)")
    lines.append("cloud-to-camera transform (x_cam = R x_cloud + t):" if result.success
                 else "transform: identity (no pose)")
    lines.append(_format_matrix(result.transform))
    w, x, y, z = result.quaternion
    lines.append(f"quaternion (w, x, y, z): {w:.6f} {x:.6f} {y:.6f} {z:.6f}")
    tx, ty, tz = result.translation
    lines.append(f"translation: {tx:.4f} {ty:.4f} {tz:.4f}")
    lines.append(f"RANSAC inliers: {result.num_inliers} of {result.num_correspondences} correspondences "
                 f"({100 * result.inlier_ratio:.1f} %)")
    if result.confidence is None:
        lines.append(f"confidence: uncalibrated (no {ckpt.name}.calibration.json; "
                     f"run scripts/calibrate_register.py --ckpt {ckpt})")
    else:
        lines.append(f"confidence: {result.confidence:.3f} = P(registered | {result.num_inliers} inliers), "
                     f"calibration {result.calibration}")
    return "\n".join(lines)


def _device(choice: str) -> str:
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return choice


def _register(args: argparse.Namespace) -> int:
    from dmm_align.inference import register, save_visualization

    if args.max_points is not None and args.max_points < 1:
        raise DataError(None, f"--max-points must be a positive number, got {args.max_points}")
    for flag, path in (("--image", args.image), ("--cloud", args.cloud), ("--intrinsics", args.intrinsics),
                       ("--ckpt", args.ckpt)):
        if not path.is_file():
            what = "not a file" if path.exists() else "file not found"
            raise DataError(path, f"{what} ({flag})")
    # register() logs its input warnings; they are printed below from the result instead
    logging.getLogger("dmm_align.inference").addHandler(logging.NullHandler())
    device = _device(args.device)
    result = register(
        args.image, args.cloud, args.intrinsics, args.ckpt,
        calibration=args.calibration, device=device, max_points=args.max_points, seed=args.seed,
    )
    for note in result.warnings:
        print(f"warning: {note}", file=sys.stderr)
    if args.viz is not None:
        save_visualization(args.image, result, args.viz)
    if args.json:
        payload = {"image": str(args.image), "cloud": str(args.cloud), "intrinsics": str(args.intrinsics),
                   "ckpt": str(args.ckpt), "device": device, **result.to_json()}
        if args.viz is not None:
            payload["viz"] = str(args.viz)
        print(json.dumps(payload))
    else:
        print(_text(result, args.ckpt))
        if args.viz is not None:
            print(f"correspondences drawn to {args.viz}")
    return 0


def run_register(args: argparse.Namespace) -> int:
    """Runs ``register``. Returns 0 (also for a failed registration), or 2 with ``error: ...`` on bad input."""
    try:
        return _register(args)
    except DataError as error:
        print(f"error: {str(error).replace(chr(10), ' ')}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # the reader of stdout went away (e.g. `| head`): no traceback
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
