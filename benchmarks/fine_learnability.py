"""How fast the fine stage learns: its top-1 point and its 5 cm hit rate against chance, step by step.

    python benchmarks/fine_learnability.py --dataset synthetic --preset strict_ds --steps 100 --overfit
    python benchmarks/fine_learnability.py --dataset redkitchen --preset strict_ds --steps 100 --overfit \\
        --loss-weights coarse=0 fine=0 fine_desc=1

Trains a preset with Adam from scratch, as ``dmm-align train`` does (neighbour caps calibrated on the
training clouds, the budget's learning rate), in a plain loop so that every step can be measured; with
``--overfit`` it repeats the first training batch, which bounds what the fine stage can fit at all. Every
``--every`` steps it averages, over the steps since the last report, the loss terms and for the rows of the
candidate patch pairs that have a GT point:

- ``top1`` / ``top1_chance``: the row's highest-scoring point is its GT point / the same for a random
  point of the patch (the fine stage's ``fine_top1`` diagnostics);
- ``hit5`` / ``hit5_chance``: that point lies within 5 cm of the pixel lifted with the query depth (the IR
  criterion) / the fraction of the patch's points that do, which is what a random pick scores.

It appends one record per invocation to ``<out>/fine_learnability.json`` (``--out``, default
``benchmarks/results``; run one invocation at a time per folder, appending is not locked) and rewrites
``fine_learnability.md`` from all records. A benchmark, not a test: numbers depend on the machine only
through wall time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, append_record, machine_info, markdown_table, model_for_training,
    require_committed_code,
)

INLIER_M = 0.05


def hit_rates(fine: Any, depth: Any, intrinsics: Any, cloud_to_image: Any) -> tuple[float, float]:
    """(hit5, hit5_chance) over the candidate rows whose pixel has a valid depth.

    Args:
        fine: the fine stage's ``LocalAssignment`` (P pairs, m rows, n columns).
        depth: (B, H, W) query depth at the original resolution.
        intrinsics: (B, 3, 3).
        cloud_to_image: (B, 4, 4) GT poses.
    """
    import torch

    from dmm_align.geometry import apply_transform, backproject, sample_depth

    batch_of = fine.pair_batch
    pixel_depth = fine.pixels.new_zeros(fine.pixels.shape[:2])  # (P, m)
    for sample in torch.unique(batch_of).tolist():
        pairs = batch_of == sample
        pixel_depth[pairs] = sample_depth(depth[sample], fine.pixels[pairs].reshape(-1, 2)).reshape(-1, fine.pixels.shape[1])
    lifted = backproject(fine.pixels, pixel_depth, intrinsics[batch_of])  # (P, m, 3)
    in_camera = apply_transform(fine.points, cloud_to_image[batch_of])  # (P, n, 3)
    near = (torch.cdist(lifted, in_camera) < INLIER_M) & fine.col_mask[:, None, :]  # (P, m, n)
    valid = (pixel_depth > 0) & (pixel_depth <= 6.0)
    if not bool(valid.any()):
        return float("nan"), float("nan")
    best = fine.scores.masked_fill(~fine.col_mask[:, None, :], float("-inf")).argmax(dim=2)
    hit = near.gather(2, best[:, :, None]).squeeze(2)
    chance = near.sum(2) / fine.col_mask.sum(1, keepdim=True).clamp_min(1)
    return float(hit[valid].float().mean()), float(chance[valid].float().mean())


def _mean(values: list[float]) -> float | None:
    values = [v for v in values if v == v]
    return statistics.fmean(values) if values else None


def run(args: argparse.Namespace, commit: str) -> dict[str, Any]:
    import torch
    from hydra.utils import instantiate

    from dmm_align.config import compose

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    overrides = [
        f"data={args.dataset}", f"model={args.preset}", f"experiment={args.budget}", f"seed={args.seed}",
        "logger=none", "paths.run_dir=" + str(args.out / ".fine_learnability_run"), "data.progress=false",
        *[f"model.loss_weights.{item}" for item in args.loss_weights], *args.overrides,
    ]
    cfg = compose("train", overrides)
    datamodule, model = model_for_training(cfg)
    optimizer = instantiate(cfg.model.optimizer)(params=[p for p in model.parameters() if p.requires_grad])
    loader = iter(datamodule.train_dataloader())
    model.train()
    batch, window, curve = None, [], []
    started = time.perf_counter()
    for step in range(1, args.steps + 1):
        if batch is None or not args.overfit:
            try:
                batch = next(loader)
            except StopIteration:
                loader = iter(datamodule.train_dataloader())
                batch = next(loader)
        output = model.model_step(batch, "train")
        optimizer.zero_grad()
        output.loss.backward()
        optimizer.step()
        fine = output.rounds[0].assignment  # the fine stage's own assignment (before any refinement)
        if fine is None:
            raise SystemExit(f"model {args.preset!r} has no fine stage to measure")
        with torch.no_grad():
            hit5, hit5_chance = hit_rates(fine, batch.depth, batch.intrinsics, batch.cloud_to_image)
        window.append({
            **{name: float(value.detach()) for name, value in output.loss_terms.items()},
            "top1": float(output.diagnostics["fine_top1"]),
            "top1_chance": float(output.diagnostics["fine_top1_chance"]),
            "hit5": hit5, "hit5_chance": hit5_chance,
        })
        if step % args.every == 0 or step == args.steps:
            point = {"step": step, "wall_s": round(time.perf_counter() - started, 1)}
            point.update({key: _mean([w[key] for w in window]) for key in window[0]})
            curve.append(point)
            print(json.dumps(point), flush=True)
            window = []
    return {
        "dataset": args.dataset, "preset": args.preset, "budget": args.budget, "seed": args.seed,
        "overfit": args.overfit, "steps": args.steps, "loss_weights": dict(cfg.model.loss_weights),
        "lr": float(cfg.model.optimizer.lr), "overrides": list(args.overrides),
        "machine": machine_info(), "git_commit": commit, "curve": curve,
    }


def _fmt(value: float | None, percent: bool = False) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f}" if percent else f"{value:.3f}"


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    lines = [
        "# Fine-stage learnability", "",
        "Generated by `benchmarks/fine_learnability.py` from `fine_learnability.json`; do not edit. Each row is "
        "the average over the steps since the previous row. top1 / hit5 in %; chance = a random point of the patch.",
        "",
    ]
    for record in records:
        weights = ", ".join(f"{k}={v:g}" for k, v in record["loss_weights"].items())
        mode = "one batch repeated" if record["overfit"] else "training set"
        lines += [
            f"## {record['dataset']} / {record['preset']} / seed {record['seed']} / {mode}", "",
            f"Budget `{record['budget']}`, lr {record['lr']:g}, loss weights {weights}"
            + (f", overrides {' '.join(record['overrides'])}" if record["overrides"] else "")
            + f"; {record['machine']}; commit {record['git_commit']}.", "",
        ]
        terms = [k for k in record["curve"][0] if k not in {"step", "wall_s", "top1", "top1_chance", "hit5", "hit5_chance"}]
        header = ["step", "wall s", *terms, "top1", "top1 chance", "hit5", "hit5 chance"]
        rows = [
            [str(p["step"]), f"{p['wall_s']:.0f}", *[_fmt(p[t]) for t in terms],
             _fmt(p["top1"], True), _fmt(p["top1_chance"], True), _fmt(p["hit5"], True), _fmt(p["hit5_chance"], True)]
            for p in record["curve"]
        ]
        lines += [markdown_table(header, rows), ""]
    path.write_text("\n".join(lines))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="synthetic", help="data config option")
    parser.add_argument("--preset", default="strict_ds", help="model preset")
    parser.add_argument("--budget", default="bench_synthetic", help="experiment config (learning rate, pair caps)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--every", type=int, default=25, help="report every N steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--overfit", action="store_true", help="repeat the first training batch")
    parser.add_argument("--loss-weights", nargs="*", default=[], metavar="TERM=LAMBDA",
                        help="override loss weights, e.g. coarse=0 fine=0 fine_desc=1")
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of the JSON and Markdown results")
    add_allow_dirty(parser)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides")
    args = parser.parse_args()
    if args.steps < 1 or args.every < 1:
        parser.error("--steps and --every must be >= 1")
    commit = require_committed_code(args.allow_dirty, [args.out])
    record = run(args, commit)
    path = args.out / "fine_learnability.json"
    records = append_record(path, record)
    write_markdown(records, args.out / "fine_learnability.md")
    print(f"wrote {path} and fine_learnability.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
