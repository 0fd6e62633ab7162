"""Fits the confidence of ``dmm-align register`` for one checkpoint: P(registered | RANSAC inliers).

    python scripts/calibrate_register.py --ckpt CKPT [--split val] [--max-pairs config|all|N] [--seeds 0 1 2 3]
        [--data-override data.KEY=VALUE]

Runs ``dmm_align.register`` on every pair of the checkpoint's validation split (the dataset of its stored
config, by default with that config's own ``data.max_pairs.val`` cap), once per point-cap draw (``--seeds``:
the pose depends on which points the cap keeps, so several draws sample what a user's one draw may give),
marks each run registered by the RR criterion (RMSE < 10 cm over the pair's cloud), fits a logistic model in
log(1 + inliers) (``dmm_align.calibration``), measures the training clouds' extent and density, and writes
``<ckpt>.calibration.json`` (plain JSON) beside the checkpoint, which ``register`` then reads.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", type=Path, required=True, help="the checkpoint")
    parser.add_argument("--split", default="val", help="pairs to fit on (default val)")
    parser.add_argument("--max-pairs", default="config",
                        help="'config' (the stored data.max_pairs, default), 'all', or a number")
    parser.add_argument("--seeds", nargs="+", default=["0", "1", "2", "3"], metavar="SEED",
                        help="point-cap draws per pair: integers, or 'eval' (the draw of dmm-align eval); "
                             "default 0 1 2 3")
    parser.add_argument("--data-override", action="append", default=[], metavar="data.KEY=VALUE",
                        help="override the stored data config (e.g. moved folders); repeatable")
    parser.add_argument("--ridge", type=float, default=1.0, help="L2 penalty of the logistic fit (default 1)")
    parser.add_argument("--out", type=Path, help="output file (default CKPT.calibration.json)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from dmm_align.calibration import calibrate_checkpoint
    from dmm_align.data.errors import DataError

    max_pairs: int | None | str = args.max_pairs
    if args.max_pairs == "all":
        max_pairs = None
    elif args.max_pairs != "config":
        max_pairs = int(args.max_pairs)
    seeds = [seed if seed == "eval" else int(seed) for seed in args.seeds]

    def progress(number: int, record, row) -> None:
        print(f"[{number + 1}] {row['pair_id']} seed {row['seed']}: inliers {row['num_inliers']}/"
              f"{row['num_correspondences']}, RMSE {row['rmse_m']:.3f} m, registered {row['registered']}", flush=True)

    try:
        calibration, rows, path = calibrate_checkpoint(
            args.ckpt, args.split, max_pairs, args.data_override, args.ridge, args.out, progress, seeds
        )
    except DataError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    pairs = calibration.source["num_pairs"]
    print(f"fitted on {pairs} {args.split} pairs x {len(seeds)} point-cap draw(s): {calibration.num_samples} runs "
          f"with a pose ({calibration.num_registered} registered), {calibration.num_failed} without")
    print(f"P(registered | inliers) = sigmoid({calibration.intercept:.4f} + {calibration.slope:.4f} * "
          f"log(1 + inliers)); log-loss {calibration.fit['log_loss']:.3f}, Brier {calibration.fit['brier']:.3f}")
    for inliers in (5, 10, 20, 30, 40, 80):
        print(f"  P(registered | {inliers:3d} inliers) = {calibration.probability(inliers):.3f}")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
