"""PIR under two definitions of a correct patch pair, and the coarse training GT under the same two.

    python benchmarks/pir_definitions.py benchmarks/runs/redkitchen/bench_redkitchen_hour/matr_baseline-s0/checkpoints/last.ckpt

- ``in_pair`` (the metric, 2D3D-MATR's 7-Scenes ``utils.py``): a predicted pair (image patch, node) is
  correct when some fine pixel of the patch and some point of the node's patch correspond under the GT pose
  (3.75 cm in 3D, 8 px in the image), searched inside the pair: the fine stage's ``patch_pairs.is_inlier``.
- ``global_nn`` (the coarse stage's training GT, :func:`dmm_align.models.matching.patches.patch_overlaps`,
  and this platform's PIR before the staged step): the pair has overlap on both sides, where a point
  overlaps when its nearest lifted pixel of the whole image is within the thresholds and a pixel when its
  nearest point of the whole cloud is: the coarse stage's ``pairs.is_inlier``.

On the test split it evaluates the checkpoint's predicted patch pairs under both (per-scene means, then the
mean, as the metric). On ``--train-batches`` training batches it compares the two GT sets over every
(patch, node) pair of each sample: how many pairs each labels positive and how far they agree, which says
whether training the coarse stage on the in-pair set would change its targets. Appends one record to
``<out>/pir_definitions.json`` and rewrites ``pir_definitions.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.geometry import apply_transform, project  # noqa: E402
from dmm_align.models.matching.coarse import CoarseMatches, CoarseMatching  # noqa: E402
from dmm_align.models.point.ops import radius_neighbors  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402
from dmm_align.types import PairBatch  # noqa: E402


def test_pir(model: Any, datamodule: Any) -> dict[str, Any]:
    """Per-scene mean PIR of the predicted patch pairs under both definitions, and their mean over scenes."""
    per_scene: dict[str, dict[str, list[float]]] = defaultdict(lambda: {"in_pair": [], "global_nn": []})
    with torch.no_grad():
        for batch in datamodule.test_dataloader():
            feats = model.encode(batch)
            coarse = model.coarse(batch, feats)
            assignment = model.fine(batch, feats, coarse)
            for b in range(batch.batch_size):
                rows = coarse.pairs.batch_index == b
                scene = per_scene[batch.scene[b]]
                scene["in_pair"].append(float(assignment.patch_pairs.is_inlier[rows].double().mean()) if rows.any() else 0.0)
                scene["global_nn"].append(float(coarse.pairs.is_inlier[rows].double().mean()) if rows.any() else 0.0)
    scenes = {
        name: {key: sum(values) / len(values) for key, values in lists.items()} | {"num_pairs": len(lists["in_pair"])}
        for name, lists in sorted(per_scene.items())
    }
    overall = {key: sum(s[key] for s in scenes.values()) / len(scenes) for key in ("in_pair", "global_nn")}
    return {"overall": overall, "per_scene": scenes}


def in_pair_gt(coarse: CoarseMatches, stage: CoarseMatching, batch: PairBatch, feats: Any, index: int) -> torch.Tensor:
    """(M_p, N_c) bool: every (patch, node) pair of sample ``index`` with a corresponding pixel-point entry.

    Every valid fine pixel is paired with all fine points within ``distance_3d`` (up to 64, nearest first)
    whose projection lies within ``distance_2d``; a pair (patch of the pixel, node whose patch holds the
    point) is then positive.
    """
    pcd = feats.pcd
    offsets_c = torch.cat([pcd.lengths_c.new_zeros(1), pcd.lengths_c.cumsum(0)])
    offsets_f = torch.cat([pcd.lengths_f.new_zeros(1), pcd.lengths_f.cumsum(0)])
    c0, c1 = int(offsets_c[index]), int(offsets_c[index + 1])
    f0, f1 = int(offsets_f[index]), int(offsets_f[index + 1])
    pixels = coarse.ground_truth.pixels[index]
    points = pcd.points_f[f0:f1]
    num_patches = coarse.img_patches.num_patches
    positive = torch.zeros(num_patches, c1 - c0, dtype=torch.bool)
    cells = torch.nonzero(pixels.valid).squeeze(1)
    if not len(cells) or not len(points):
        return positive
    one = torch.ones(1, dtype=torch.long)
    neighbors = radius_neighbors(pixels.points_cloud[cells], one * len(cells), points, one * len(points), stage.distance_3d, 64)
    projected, _ = project(apply_transform(points, batch.cloud_to_image[index]), batch.intrinsics[index])
    cell, slot = torch.nonzero(neighbors < len(points), as_tuple=True)
    point = neighbors[cell, slot]
    close = (projected[point] - pixels.pixels[cells[cell]]).norm(dim=-1) < stage.distance_2d
    cell, point = cells[cell[close]], point[close]
    # the node whose patch holds each point (-1: in no patch)
    patch_index = coarse.node_patches.index[c0:c1]  # (N_c, k), global fine indices padded with N_f
    holder = torch.full((len(points),), -1, dtype=torch.long)
    node, _ = torch.nonzero(patch_index < pcd.points_f.shape[0], as_tuple=True)
    holder[patch_index[patch_index < pcd.points_f.shape[0]] - f0] = node
    patch_of_cell = torch.empty(coarse.img_patches.pixels_net.shape[0], dtype=torch.long)
    patch_of_cell[coarse.img_patches.fine_index.reshape(-1)] = torch.arange(num_patches).repeat_interleave(
        coarse.img_patches.fine_index.shape[1]
    )
    held = holder[point] >= 0
    positive[patch_of_cell[cell[held]], holder[point[held]]] = True
    valid = coarse.node_patches.node_valid[c0:c1]
    return positive & valid[None]


def training_gt_agreement(model: Any, datamodule: Any, num_batches: int) -> dict[str, Any]:
    """Over training batches: positives of each GT definition and their overlap, summed over samples."""
    stage = model.coarse
    totals = {"global_nn": 0, "in_pair": 0, "both": 0, "samples": 0}
    with torch.no_grad():
        for i, batch in enumerate(datamodule.train_dataloader()):
            if i >= num_batches:
                break
            feats = model.encode(batch)
            coarse = stage(batch, feats)  # eval mode: the GT is the same as in training
            offsets_c = torch.cat([feats.pcd.lengths_c.new_zeros(1), feats.pcd.lengths_c.cumsum(0)])
            for b in range(batch.batch_size):
                gt = coarse.ground_truth.overlaps[b]
                num_nodes = int(offsets_c[b + 1] - offsets_c[b])
                global_nn = torch.zeros(coarse.img_patches.num_patches, num_nodes, dtype=torch.bool)
                global_nn[gt.img_patch, gt.node] = True
                global_nn &= coarse.node_patches.node_valid[int(offsets_c[b]) : int(offsets_c[b + 1])][None]
                in_pair = in_pair_gt(coarse, stage, batch, feats, b)
                totals["global_nn"] += int(global_nn.sum())
                totals["in_pair"] += int(in_pair.sum())
                totals["both"] += int((global_nn & in_pair).sum())
                totals["samples"] += 1
    union = totals["global_nn"] + totals["in_pair"] - totals["both"]
    return {
        **totals,
        "global_nn_in_in_pair": totals["both"] / max(totals["global_nn"], 1),
        "in_pair_in_global_nn": totals["both"] / max(totals["in_pair"], 1),
        "jaccard": totals["both"] / max(union, 1),
    }


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    lines = ["# PIR under two patch-pair definitions", "",
             "Written by `benchmarks/pir_definitions.py` (see its docstring for the two definitions).", ""]
    rows = [[r["checkpoint"], r["data"], r["commit"], f"{100 * r['test']['overall']['in_pair']:.1f} %",
             f"{100 * r['test']['overall']['global_nn']:.1f} %", str(sum(s["num_pairs"] for s in r["test"]["per_scene"].values()))]
            for r in records]
    lines += ["## Test PIR of the predicted patch pairs", "",
              markdown_table(["checkpoint", "data", "commit", "PIR in_pair (metric)", "PIR global_nn (before)", "pairs"], rows), ""]
    rows = [[r["checkpoint"], str(r["train_gt"]["samples"]), str(r["train_gt"]["global_nn"]), str(r["train_gt"]["in_pair"]),
             f"{100 * r['train_gt']['global_nn_in_in_pair']:.1f} %", f"{100 * r['train_gt']['in_pair_in_global_nn']:.1f} %",
             f"{r['train_gt']['jaccard']:.3f}"] for r in records]
    lines += ["## Coarse training GT over all (patch, node) pairs of training samples", "",
              markdown_table(["checkpoint", "samples", "global_nn positives", "in_pair positives",
                              "global_nn also in_pair", "in_pair also global_nn", "Jaccard"], rows), ""]
    lines += ["Commands:", ""] + [f"- `{r['command']}` ({r['machine']}, {r['seconds']:.0f} s)" for r in records]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a trained checkpoint (its stored config gives the data)")
    parser.add_argument("--train-batches", type=int, default=16, help="training batches for the GT comparison")
    parser.add_argument("--max-pairs", type=int, default=None, help="cap on the test pairs (default: all)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of the records")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    commit = require_committed_code(args.allow_dirty, [args.out])
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    model = load_model_from_checkpoint(args.checkpoint).eval()
    cfg = OmegaConf.create(model.run_config)
    cfg.data.max_pairs.test = args.max_pairs
    cfg.data.progress = False
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("fit")
    datamodule.setup("test")
    record = {
        "checkpoint": str(args.checkpoint),
        "data": cfg.data.name,
        "commit": commit,
        "machine": machine_info(),
        "command": "python benchmarks/pir_definitions.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "test": test_pir(model, datamodule),
        "train_gt": training_gt_agreement(model, datamodule, args.train_batches),
    }
    record["seconds"] = time.perf_counter() - start
    records = append_record(args.out / "pir_definitions.json", record, replaces=lambda r: r["checkpoint"] == record["checkpoint"])
    write_markdown(records, args.out / "pir_definitions.md")
    print((args.out / "pir_definitions.md").read_text())


if __name__ == "__main__":
    main()
