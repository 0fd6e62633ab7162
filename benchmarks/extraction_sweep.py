"""IR and FMR of one trained checkpoint under different extraction settings, against chance on its coarse stage.

    python benchmarks/extraction_sweep.py benchmarks/runs/redkitchen/bench_redkitchen_1000/partial_ds_dustbin-s0/checkpoints/last.ckpt

The checkpoint's model encodes each test batch and runs its coarse stage once; its fine stage's local
assignment is then read by one ``BestPerRow`` extraction per setting (weight threshold x per-sample cap
``max_correspondences`` x mutual check ``--mutual off on`` x what the cap ranks by, ``--rank weight score``;
the dustbin veto as stored in the checkpoint or off with ``--no-dustbin-veto``), and ``chance`` is a second
fine stage with the model's fine-stage settings and a random point of the patch per pixel
(``RandomAssignment(seed=0)``) on the same patch pairs, capped the same way. IR and FMR follow the
protocol (5 cm, 10 %) on the extracted correspondences; no pose is solved. It appends one record to ``<out>/extraction_sweep.json`` and rewrites ``extraction_sweep.md`` from all of
them. A benchmark, not a test: which settings to put into a training budget is for its records to show.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, ROOT, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.metrics.registration import THRESHOLD_PRESETS, correspondence_residuals  # noqa: E402
from dmm_align.models.matching.extraction import BestPerRow  # noqa: E402
from dmm_align.models.matching.fine import LocalMatching  # noqa: E402
from dmm_align.models.matching.formulations import FineFormulation, MutualTopK, RandomAssignment  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402


def _pair_ir(corr, batch, index: int, inlier_m: float) -> float:
    residual, valid = correspondence_residuals(
        corr, batch.depth[index], batch.intrinsics[index], batch.cloud_to_image[index]
    )
    return float(((residual < inlier_m) & valid).double().mean()) if len(corr) else 0.0


def fine_stage_like(fine: LocalMatching, formulation: FineFormulation) -> LocalMatching:
    """A new fine stage with ``fine``'s settings (candidates, GT thresholds, descriptor loss) and another
    formulation, in eval mode; ``fine`` itself is left as it is."""
    return LocalMatching(
        formulation,
        num_candidates=fine.num_candidates,
        distance_3d=fine.distance_3d,
        distance_2d=fine.distance_2d,
        gt_mutual=fine.gt_mutual,
        descriptor_correspondences=fine.descriptor_correspondences,
        descriptor_negative_3d=fine.descriptor_negative_3d,
        descriptor_negative_2d=fine.descriptor_negative_2d,
    ).eval()


def learned_fine_stages(fine: LocalMatching, thresholds: list[float]) -> dict[float, LocalMatching]:
    """The learned fine stage per extraction threshold: the model's own, except that a mutual top-k
    formulation, whose minimal cosine is the extraction threshold (``model.fine.formulation.threshold:
    ${model.extraction.threshold}``), gets a new formulation with that threshold."""
    stages = {}
    for threshold in dict.fromkeys(thresholds):
        own = fine.formulation
        if isinstance(own, MutualTopK) and own.threshold != threshold:
            stages[threshold] = fine_stage_like(fine, MutualTopK(k=own.k, threshold=threshold, margins=own.margins))
        else:
            stages[threshold] = fine
    return stages


def sweep(
    ckpt: Path, thresholds: list[float], caps: list[int | None], mutuals: list[bool], ranks: list[str],
    veto: bool | None, max_pairs: int | None,
) -> list[dict[str, Any]]:
    """One row per (source, threshold, cap, mutual, rank): mean IR, FMR and correspondence count over the test pairs.

    Per test batch the model encodes and runs its coarse stage once; the learned fine stage (see
    :func:`learned_fine_stages`) and a chance fine stage (``RandomAssignment(seed=0)`` with the model's
    fine-stage settings) read the same patch pairs, and one ``BestPerRow`` per setting extracts from their
    local assignments.
    """
    model = load_model_from_checkpoint(ckpt).eval()
    if not isinstance(model.fine, LocalMatching):
        raise SystemExit(f"{ckpt}: the sweep needs a model with a local fine stage, got {type(model.fine).__name__}")
    if veto is None:
        if not isinstance(model.extraction, BestPerRow):
            raise SystemExit(f"{ckpt}: the sweep reads the dustbin veto of a best_per_row extraction, got "
                             f"{type(model.extraction).__name__}; pass --no-dustbin-veto")
        veto = model.extraction.reject_dustbin_rows
    cfg = OmegaConf.create(model.run_config)
    if max_pairs is not None:
        cfg.data.max_pairs.test = max_pairs
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("test")
    protocol = THRESHOLD_PRESETS["matr"]
    learned = learned_fine_stages(model.fine, thresholds)
    chance = fine_stage_like(model.fine, RandomAssignment(seed=0))
    settings = [("learned", t, c, u, r) for t in thresholds for c in caps for u in mutuals for r in ranks]
    settings += [("chance", 0.0, c, u, r) for c in caps for u in mutuals for r in ranks]
    extractions = {
        (threshold, cap, mutual, rank): BestPerRow(
            threshold=threshold, reject_dustbin_rows=veto, mutual=mutual, max_correspondences=cap,
            rank_by_score=rank == "score",
        ).eval()
        for _, threshold, cap, mutual, rank in settings
    }
    per_pair: dict[tuple, list[tuple[float, int]]] = {s: [] for s in settings}
    with torch.no_grad():
        for batch in datamodule.test_dataloader():
            feats = model.encode(batch)
            coarse = model.coarse(batch, feats)
            assignments = {("learned", t): stage(batch, feats, coarse) for t, stage in learned.items()}
            assignments["chance"] = chance(batch, feats, coarse)
            for source, threshold, cap, mutual, rank in settings:
                assignment = assignments[("learned", threshold) if source == "learned" else "chance"]
                corr = extractions[(threshold, cap, mutual, rank)](assignment, batch)
                for b in range(batch.batch_size):
                    sample = corr.of_sample(b)
                    per_pair[(source, threshold, cap, mutual, rank)].append((_pair_ir(sample, batch, b, protocol.inlier_m), len(sample)))
    rows = []
    for (source, threshold, cap, mutual, rank), values in per_pair.items():
        irs = [ir for ir, _ in values]
        rows.append({
            "source": source, "threshold": threshold, "cap": cap, "mutual": mutual, "rank": rank,
            "pairs": len(values),
            "IR": sum(irs) / len(irs), "FMR": sum(ir >= protocol.fmr_ratio for ir in irs) / len(irs),
            "correspondences": sum(n for _, n in values) / len(values),
        })
    return rows


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    text = [
        "# Extraction sweep",
        "",
        "Generated by `benchmarks/extraction_sweep.py` from `extraction_sweep.json`; do not edit. Test split; IR",
        "and FMR in %; chance = a random point of the patch per pixel on the same coarse stage, capped the same way.",
    ]
    for record in records:
        text += ["", f"## {record['checkpoint']}", "", f"`{record['command']}`; {record['machine']}; commit "
                 f"{record['git_commit']}; dustbin veto {record['dustbin_veto']}; {record['wall_s']:.0f} s.", ""]
        rows = [[r["source"], f"{r['threshold']:g}", "all" if r["cap"] is None else str(r["cap"]),
                 "yes" if r.get("mutual") else "no", r.get("rank", "weight"), f"{100 * r['IR']:.2f}", f"{100 * r['FMR']:.1f}", f"{r['correspondences']:.0f}", str(r["pairs"])]
                for r in record["rows"]]
        text.append(markdown_table(["source", "threshold", "cap", "mutual", "cap ranks by", "IR", "FMR", "corr. per pair", "pairs"], rows))
    path.write_text("\n".join(text) + "\n")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.1, 0.0])
    parser.add_argument("--caps", nargs="+", default=["all", "200", "50"], help="per-sample caps; 'all' = none")
    parser.add_argument("--mutual", nargs="+", choices=["off", "on"], default=["off"],
                        help="mutual check settings: a row's best entry must also be its column's best")
    parser.add_argument("--rank", nargs="+", choices=["weight", "score"], default=["weight"],
                        help="what the per-pair cap ranks by: the assignment weight or the fine score")
    parser.add_argument("--no-dustbin-veto", action="store_true", help="extraction keeps rows a dustbin claims")
    parser.add_argument("--max-pairs", type=int, default=None, help="test pairs (default: the checkpoint's)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of extraction_sweep.{json,md}")
    add_allow_dirty(parser)
    args = parser.parse_args()
    commit = require_committed_code(args.allow_dirty, [args.out])
    if not args.checkpoint.is_file():
        parser.error(f"{args.checkpoint}: checkpoint not found")
    try:
        caps = [None if c == "all" else int(c) for c in args.caps]
    except ValueError:
        parser.error(f"--caps takes integers or 'all', got {args.caps}")
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    mutuals = [m == "on" for m in dict.fromkeys(args.mutual)]
    ranks = list(dict.fromkeys(args.rank))
    rows = sweep(args.checkpoint, args.thresholds, caps, mutuals, ranks, False if args.no_dustbin_veto else None, args.max_pairs)
    try:
        checkpoint = str(args.checkpoint.resolve().relative_to(ROOT))
    except ValueError:
        checkpoint = str(args.checkpoint)
    record = {
        "checkpoint": checkpoint, "command": "python benchmarks/extraction_sweep.py " + " ".join(sys.argv[1:]),
        "machine": machine_info(), "git_commit": commit, "dustbin_veto": not args.no_dustbin_veto,
        "wall_s": time.perf_counter() - started, "rows": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    json_path = args.out / "extraction_sweep.json"
    records = append_record(json_path, record)
    write_markdown(records, args.out / "extraction_sweep.md")
    for r in rows:
        print(f"{r['source']:7s} threshold {r['threshold']:g} cap {r['cap']} mutual {r['mutual']} rank {r['rank']}: IR {100 * r['IR']:.2f} % "
              f"FMR {100 * r['FMR']:.1f} % ({r['correspondences']:.0f} per pair)")
    print(f"wrote {json_path} and extraction_sweep.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
