"""What the differentiable hinge does on trained checkpoints: its offsets, its uncertainty, its DPnP pose.

    python benchmarks/hinge_diagnostics.py CKPT [CKPT ...] [--max-pairs N] [--ransac-iterations 50000]

Per checkpoint, on its own test split (the config stored in the checkpoint), every pair runs the inference
stages (encode, coarse, fine, the loop); then, on the final round:

- IR of the extracted correspondences and of the hinge's corrected ones (what the offsets do to IR), and the
  share of correspondences whose GT reprojection residual is below the protocol's RANSAC threshold (8 px);
- the offsets' mean magnitude (cm, px) and, with an uncertainty head, how well sigma ranks the matches: the
  AUROC of ``-sigma`` for "residual under the GT pose < 8 px" (0.5: no better than chance);
- RR / median RRE / median RTE of four poses on the same correspondences: the protocol's PnP-RANSAC, the
  hinge's DPnP pose, DPnP's own RANSAC initialization alone, and a plain DPnP (no heads, the hinge's solver
  settings) - for a checkpoint without a differentiable hinge the last shows what DPnP as a solver gives
  without training through it.

Appends one record per checkpoint to ``<out>/hinge_diagnostics.json`` (``--out``, default
``benchmarks/results``; replacing one of the same checkpoint path) and rewrites ``hinge_diagnostics.md``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.geometry.dpnp import initial_pose_ransac, reprojection_residuals  # noqa: E402
from dmm_align.metrics.registration import THRESHOLD_PRESETS, evaluate_pair  # noqa: E402
from dmm_align.models.base import HingeInput  # noqa: E402
from dmm_align.models.hinge import DPnPHinge, pad_by_sample  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402
from dmm_align.types import Correspondences, PairBatch, PoseEstimate  # noqa: E402

NAME = "hinge_diagnostics"  # of the record file and its table in --out
POSES = ("ransac", "dpnp", "dpnp_init", "dpnp_plain")


def auroc(scores: torch.Tensor, positive: torch.Tensor) -> float | None:
    """Area under the ROC curve of ``scores`` for the boolean labels (Mann-Whitney, ties half); None when
    one class is empty.

    Example:
        >>> auroc(torch.tensor([0.9, 0.8, 0.1]), torch.tensor([True, True, False]))
        1.0
    """
    pos, neg = int(positive.sum()), int((~positive).sum())
    if pos == 0 or neg == 0:
        return None
    ranks = torch.empty_like(scores, dtype=torch.float64)
    order = torch.argsort(scores)
    ranks[order] = torch.arange(1, scores.numel() + 1, dtype=torch.float64)
    for value in torch.unique(scores):  # average ranks over ties
        tied = scores == value
        if int(tied.sum()) > 1:
            ranks[tied] = ranks[tied].mean()
    return float((ranks[positive].sum() - pos * (pos + 1) / 2) / (pos * neg))


def _pixel_residual(batch: PairBatch, corr: Correspondences) -> torch.Tensor:
    """(K,) reprojection residual in pixels of each correspondence under the GT pose."""
    index = corr.batch_index
    residual = reprojection_residuals(batch.cloud_to_image[index], corr.pixels[:, None], corr.points[:, None],
                                      batch.intrinsics[index])
    return residual[:, 0].norm(dim=-1)


def _plain_dpnp(hinge: Any) -> DPnPHinge:
    """DPnP without heads, with the checkpoint's hinge settings where it has a DPnP hinge."""
    settings = {}
    if isinstance(hinge, DPnPHinge):
        settings = {"iterations": hinge.iterations, "huber": hinge.huber, "damping": hinge.damping,
                    "init_top": hinge.init_top, "init_iterations": hinge.init_iterations,
                    "reprojection_error": hinge.reprojection_error, "seed": hinge.seed}
    return DPnPHinge(**settings).eval()


def _dpnp_init(plain: DPnPHinge, batch: PairBatch, corr: Correspondences, log_sigma: torch.Tensor | None) -> PoseEstimate:
    """The hinge's RANSAC initialization alone (on the corrected correspondences, weights w / sigma^2)."""
    weights = corr.weights if log_sigma is None else corr.weights * torch.exp(-2.0 * log_sigma)
    padded = pad_by_sample(corr.pixels, corr.points, weights, corr.batch_index, batch.batch_size)
    transform, success = initial_pose_ransac(
        padded.pixels, padded.points, padded.weights, batch.intrinsics, top=plain.init_top,
        reprojection_error=plain.reprojection_error, ransac_iterations=plain.init_iterations, seed=plain.seed,
    )
    return PoseEstimate(transform, success, "dpnp_init")


def diagnose(ckpt: Path, max_pairs: int | None, ransac_iterations: int, commit: str) -> dict[str, Any]:
    model = load_model_from_checkpoint(ckpt).eval()
    cfg = OmegaConf.create(model.run_config)
    if max_pairs is not None:
        cfg.data.max_pairs.test = max_pairs
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("test")
    thresholds = THRESHOLD_PRESETS["matr"]
    pixel_threshold = float(cfg.protocol.ransac_px)
    plain = _plain_dpnp(model.hinge)
    pairs: list[dict[str, Any]] = []
    scores, labels, moved_3d, moved_2d = [], [], [], []
    started = time.perf_counter()
    with torch.no_grad():
        for batch in datamodule.test_dataloader():
            feats = model.encode(batch)
            coarse = model.coarse(batch, feats)
            assignment = model.fine(batch, feats, coarse)
            final = model.close_loop(batch, feats, assignment, training=False)[-1]
            extracted, hinge = final.correspondences, final.hinge
            corrected = hinge.correspondences
            poses = {
                "ransac": model.pose_solver(corrected.detach(), batch.intrinsics, batch.batch_size,
                                            iterations=ransac_iterations),
                "dpnp": hinge.pose,
                "dpnp_init": _dpnp_init(plain, batch, corrected, hinge.log_sigma),
                "dpnp_plain": plain(HingeInput(batch, feats, final.assignment, extracted, None, True)).pose,
            }
            if hinge.offsets_3d is not None:
                moved_3d.append(hinge.offsets_3d.norm(dim=1))
            if hinge.offsets_2d is not None:
                moved_2d.append(hinge.offsets_2d.norm(dim=1))
            if hinge.log_sigma is not None and len(corrected):
                scores.append(-hinge.log_sigma)
                labels.append(_pixel_residual(batch, corrected) < pixel_threshold)
            for b in range(batch.batch_size):
                pairs.append(_pair(batch, b, extracted, corrected, poses, thresholds, pixel_threshold))
    return _summary(ckpt, model, pairs, scores, labels, moved_3d, moved_2d, time.perf_counter() - started,
                    ransac_iterations, commit)


def _pair(batch: PairBatch, b: int, extracted: Correspondences, corrected: Correspondences,
          poses: dict[str, PoseEstimate | None], thresholds: Any, pixel_threshold: float) -> dict[str, Any]:
    """One pair's IR before / after the hinge, its pixel-inlier shares, and each pose's RR / RRE / RTE."""
    row: dict[str, Any] = {"pair_id": batch.pair_id[b]}
    for name, corr in (("extracted", extracted.of_sample(b)), ("hinge", corrected.of_sample(b))):
        metrics = evaluate_pair(corr, batch.depth[b], batch.intrinsics[b], batch.cloud_to_image[b],
                                batch.points_of(b), None, thresholds)
        row[f"IR_{name}"] = metrics.ir
        row[f"px_inliers_{name}"] = (
            float((_pixel_residual(batch, corr) < pixel_threshold).double().mean()) if len(corr) else 0.0
        )
        row[f"count_{name}"] = len(corr)
    for name, pose in poses.items():
        if pose is None:
            continue
        estimate = pose.transform[b] if bool(pose.success[b]) else None
        metrics = evaluate_pair(corrected.of_sample(b), batch.depth[b], batch.intrinsics[b], batch.cloud_to_image[b],
                                batch.points_of(b), estimate, thresholds)
        row[name] = {"registered": metrics.rr_hit, "success": metrics.pose_success, "RRE_deg": metrics.rre_deg,
                     "RTE_m": metrics.rte_m}
    return row


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _summary(ckpt: Path, model: Any, pairs: list[dict[str, Any]], scores: list[torch.Tensor], labels: list[torch.Tensor],
             moved_3d: list[torch.Tensor], moved_2d: list[torch.Tensor], seconds: float,
             ransac_iterations: int, commit: str) -> dict[str, Any]:
    count = len(pairs)
    poses = {}
    for name in POSES:
        rows = [p[name] for p in pairs if name in p]
        if rows:
            poses[name] = {
                "RR": sum(r["registered"] for r in rows) / len(rows),
                "success": sum(r["success"] for r in rows) / len(rows),
                "median_RRE_deg": _median([r["RRE_deg"] for r in rows]),
                "median_RTE_m": _median([r["RTE_m"] for r in rows]),
            }
    mean = lambda key: sum(p[key] for p in pairs) / count  # noqa: E731
    return {
        "checkpoint": str(ckpt),
        "preset": model.preset_name,
        "hinge": type(model.hinge).__name__,
        "seed": (model.run_config or {}).get("seed"),
        "num_pairs": count,
        "IR_extracted": mean("IR_extracted"),
        "IR_hinge": mean("IR_hinge"),
        "px_inliers_extracted": mean("px_inliers_extracted"),
        "px_inliers_hinge": mean("px_inliers_hinge"),
        "correspondences": mean("count_hinge"),
        "offset_3d_cm": float(torch.cat(moved_3d).mean()) * 100 if moved_3d else None,
        "offset_2d_px": float(torch.cat(moved_2d).mean()) if moved_2d else None,
        "sigma_auroc": auroc(torch.cat(scores), torch.cat(labels)) if scores else None,
        "poses": poses,
        "ransac_iterations": ransac_iterations,
        "seconds": seconds,
        "git_commit": commit,
        "machine": machine_info(),
        "command": "python benchmarks/hinge_diagnostics.py " + str(ckpt),
        "pairs": pairs,
    }


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _num(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    headers = ["checkpoint", "preset", "seed", "pairs", "IR extracted / hinge (%)", "< 8 px extracted / hinge (%)",
               "offset cm / px", "sigma AUROC"] + [f"RR {p} (%)" for p in POSES] + ["median RRE ransac / dpnp (deg)"]
    rows = []
    for r in records:
        poses = r["poses"]
        rr = [_pct(poses.get(p, {}).get("RR")) for p in POSES]
        rre = f"{_num(poses.get('ransac', {}).get('median_RRE_deg'))} / {_num(poses.get('dpnp', {}).get('median_RRE_deg'))}"
        rows.append([
            f"`{Path(r['checkpoint']).parent.parent.name}`", r["preset"], str(r["seed"]), str(r["num_pairs"]),
            f"{_pct(r['IR_extracted'])} / {_pct(r['IR_hinge'])}",
            f"{_pct(r['px_inliers_extracted'])} / {_pct(r['px_inliers_hinge'])}",
            f"{_num(r['offset_3d_cm'])} / {_num(r['offset_2d_px'])}", _num(r["sigma_auroc"]), *rr, rre,
        ])
    commits = sorted({r["git_commit"] for r in records})
    text = [
        "# Hinge diagnostics",
        "",
        "`python benchmarks/hinge_diagnostics.py CKPT ...` (module docstring: what each column is). Poses on the same "
        "corrected correspondences: `ransac` the protocol's PnP-RANSAC, `dpnp` the hinge's pose, `dpnp_init` its "
        "RANSAC start alone, `dpnp_plain` DPnP without heads. Commits: " + ", ".join(commits) + ".",
        "",
        markdown_table(headers, rows),
        "",
    ]
    path.write_text("\n".join(text))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--max-pairs", type=int, default=None, help="test pairs per checkpoint (default: all)")
    parser.add_argument("--ransac-iterations", type=int, default=50000, help="the protocol pose's RANSAC iterations")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"folder of {NAME}.{{json,md}}")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    for ckpt in args.checkpoints:  # every one before the first is diagnosed: a typo must not cost a run
        if not ckpt.is_file():
            parser.error(f"{ckpt}: no such checkpoint")
    commit = require_committed_code(args.allow_dirty, [args.out])
    records: list[dict[str, Any]] = []
    for ckpt in args.checkpoints:
        record = diagnose(ckpt, args.max_pairs, args.ransac_iterations, commit)
        records = append_record(args.out / f"{NAME}.json", record,
                                replaces=lambda r, path=str(ckpt): r.get("checkpoint") == path)
        print(f"{ckpt}: {record['num_pairs']} pairs in {record['seconds']:.0f} s")
    write_markdown(records, args.out / f"{NAME}.md")
    print(f"wrote {args.out / NAME}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
