"""What limits RR on trained checkpoints: for each pair RANSAC fails on, whether the correspondences carry the
pose and RANSAC missed it, or they do not carry it.

    python benchmarks/rr_limits.py CKPT [CKPT ...] [--max-pairs N] [--ransac-iterations 50000] [--set KEY=VALUE ...]

Per checkpoint, on its own test split (the config stored in the checkpoint, then ``--set``'s overrides, e.g.
``data.max_pairs.test=null``: every test pair of a budget that tests on fewer), every pair runs the inference
stages (encode, coarse, fine, the loop); on the final round's correspondences, with the protocol's
PnP-RANSAC (P3P, the protocol's pixel threshold ``tau``, 8 px in the reference protocol):

- ``protocol``: RANSAC on every correspondence, the evaluation's own pose;
- ``gt_consensus``: RANSAC on those within ``tau`` of their projection under the GT pose only: the GT pose's
  consensus, the set RANSAC would ideally keep;
- ``inliers``: RANSAC on IR's inliers only (3D residual under the GT pose below the protocol's 5 cm).

A pair registers when the pose's RMSE over its cloud is under the protocol's 10 cm (RR's criterion). Each
pair the protocol fails on gets the first reason that holds:

- ``too_few``: the GT pose's consensus holds fewer than ``MIN_CONSENSUS`` correspondences;
- ``imprecise``: RANSAC on the GT consensus alone does not register: the matches that agree with the right
  pose do not pin it (too imprecise, or too bunched in the image or in depth);
- ``search``: the GT pose's consensus is larger than that of the pose RANSAC returned: a better hypothesis
  existed and RANSAC stopped before sampling it (more iterations or a higher confidence would help);
- ``biased``: a wrong pose near the right one (its RMSE under twice RR's threshold) has a consensus at least
  as large: matches within the threshold of the right pose but off it the same way pull the pose away;
- ``outliers``: a wrong pose farther away has a consensus at least as large: the wrong matches agree with
  one another more than the right ones do (RANSAC's objective, not its search, fails).

Appends one record per checkpoint to ``<out>/rr_limits.json`` (``--out``, default ``benchmarks/results``;
replacing one of the same checkpoint path), with every pair's row, and rewrites ``rr_limits.md``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.geometry.camera import project, sample_depth  # noqa: E402
from dmm_align.geometry.dpnp import reprojection_residuals  # noqa: E402
from dmm_align.geometry.se3 import apply_transform  # noqa: E402
from dmm_align.metrics.registration import (  # noqa: E402
    Thresholds, correspondence_residuals, get_thresholds, registration_rmse,
)
from dmm_align.models.pose_solvers import PoseSolver  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402
from dmm_align.types import Correspondences  # noqa: E402

NAME = "rr_limits"  # of the record file and its table in --out
POSES = ("protocol", "gt_consensus", "inliers")
REASONS = ("too_few", "imprecise", "search", "biased", "outliers")
MIN_CONSENSUS = 6  # P3P samples 4; two more over-determine the final refit


def pixel_residuals(transform: torch.Tensor, corr: Correspondences, intrinsics: torch.Tensor) -> torch.Tensor:
    """(K,) reprojection residuals in pixels of one pair's correspondences under ``transform`` (4, 4)."""
    if len(corr) == 0:
        return corr.pixels.new_zeros(0, dtype=torch.float64)
    residual = reprojection_residuals(transform[None].double(), corr.pixels[None].double(),
                                      corr.points[None].double(), intrinsics[None].double())
    return residual[0].norm(dim=-1)


def pose_error(estimate: torch.Tensor, cloud_to_image: torch.Tensor) -> dict[str, Any]:
    """Where the estimated camera sits relative to the GT one: the rotation angle between them (degrees) and
    the shift of the camera centre (metres) in the GT camera's axes (x right, y down, z forward); a bias that
    many pairs share shows in the medians of the shift."""
    estimate, cloud_to_image = estimate.double(), cloud_to_image.double()

    def centre(transform: torch.Tensor) -> torch.Tensor:
        return -transform[:3, :3].T @ transform[:3, 3]

    relative = estimate[:3, :3] @ cloud_to_image[:3, :3].T
    cosine = ((torch.diagonal(relative).sum() - 1.0) / 2.0).clamp(-1.0, 1.0)
    shift = cloud_to_image[:3, :3] @ (centre(estimate) - centre(cloud_to_image))
    return {"rotation_deg": float(torch.rad2deg(torch.arccos(cosine))), "camera_shift_m": shift.tolist()}


def radial_scale(corr: Correspondences, cloud_to_image: torch.Tensor, intrinsics: torch.Tensor) -> float | None:
    """The least-squares scale ``s`` of the matched pixels about the principal point against the points' GT
    projections, ``q - c ~ s (pi(T p) - c)``, over ``corr`` (None for fewer than 2). ``s < 1``: the matches sit
    closer to the image centre than the GT pose projects their points, as from a colour camera whose focal
    length is shorter than the intrinsics say; PnP with those intrinsics explains it by moving the camera back."""
    if len(corr) < 2:
        return None
    centre = intrinsics[:2, 2].double()
    projected = project(apply_transform(corr.points.double(), cloud_to_image.double()), intrinsics.double())[0]
    projected, matched = projected - centre, corr.pixels.double() - centre
    return float((matched * projected).sum() / projected.square().sum().clamp_min(1e-12))


def depth_offsets(corr: Correspondences, cloud_to_image: torch.Tensor, depth: torch.Tensor,
                  max_depth: float = 6.0) -> torch.Tensor:
    """(K,) each matched point's depth in the GT camera minus the query depth at its pixel (metres; negative:
    the point lies in front of the surface the pixel sees); NaN where the depth is invalid."""
    z = apply_transform(corr.points.double(), cloud_to_image.double())[:, 2]
    seen = sample_depth(depth.detach(), corr.pixels.detach().double()).double()
    valid = torch.isfinite(seen) & (seen > 0) & (seen <= max_depth)
    return torch.where(valid, z - seen, torch.full_like(z, float("nan")))


def _nan_median(values: torch.Tensor) -> float | None:
    finite = values[torch.isfinite(values)]
    return float(finite.median()) if finite.numel() else None


def image_spread(pixels: torch.Tensor) -> float | None:
    """RMS distance in pixels of ``pixels`` (K, 2) to their centroid; None for fewer than 2."""
    if pixels.shape[0] < 2:
        return None
    centred = pixels.double() - pixels.double().mean(dim=0)
    return float(centred.square().sum(dim=1).mean().sqrt())


def _subset(corr: Correspondences, keep: torch.Tensor) -> Correspondences:
    """The correspondences where ``keep`` (K,) is true."""
    return Correspondences(corr.pixels[keep], corr.points[keep], corr.weights[keep], corr.batch_index[keep])


def _solve(
    solver: PoseSolver, corr: Correspondences, intrinsics: torch.Tensor, points: torch.Tensor,
    cloud_to_image: torch.Tensor, iterations: int,
) -> tuple[torch.Tensor | None, float | None]:
    """The solver's pose on one pair's correspondences and its RMSE over the cloud (None, None on failure)."""
    single = Correspondences(corr.pixels, corr.points, corr.weights, torch.zeros_like(corr.batch_index))
    pose = solver(single, intrinsics[None], 1, iterations=iterations)
    if not bool(pose.success[0]):
        return None, None
    estimate = pose.transform[0]
    return estimate, registration_rmse(points, estimate, cloud_to_image)


def pair_limits(
    corr: Correspondences, intrinsics: torch.Tensor, depth: torch.Tensor, cloud_to_image: torch.Tensor,
    points: torch.Tensor, solver: PoseSolver, thresholds: Thresholds, pixel_threshold: float, iterations: int,
    max_depth: float = 6.0,
) -> dict[str, Any]:
    """One pair's poses from the three correspondence sets, its consensus counts and, when the protocol's pose
    fails, the reason (module docstring).

    Args:
        corr: the pair's K correspondences (pixels at the original resolution).
        intrinsics: (3, 3); depth: (H, W) query depth in metres; cloud_to_image: (4, 4) GT pose.
        points: (N, 3) the pair's cloud (RMSE is over it).
        solver: the protocol's pose solver; thresholds: the protocol's; pixel_threshold: its RANSAC threshold.
        iterations: RANSAC iterations of every pose.
    """
    gt_residual = pixel_residuals(cloud_to_image, corr, intrinsics)
    gt_consensus = gt_residual < pixel_threshold
    residual_3d, _ = correspondence_residuals(corr, depth, intrinsics, cloud_to_image, max_depth)
    inliers = residual_3d < thresholds.inlier_m
    row: dict[str, Any] = {
        "correspondences": len(corr),
        "inliers": int(inliers.sum()),
        "gt_consensus": int(gt_consensus.sum()),
        "gt_consensus_spread_px": image_spread(corr.pixels[gt_consensus]),
        "inlier_radial_scale": radial_scale(_subset(corr, inliers), cloud_to_image, intrinsics),
    }

    def solve(subset: Correspondences) -> tuple[torch.Tensor | None, float | None]:
        return _solve(solver, subset, intrinsics, points, cloud_to_image, iterations)

    def registers(rmse: float | None) -> bool:
        return rmse is not None and rmse < thresholds.rmse_m

    estimate, row["rmse_protocol"] = solve(corr)
    row["registered_protocol"] = registers(row["rmse_protocol"])
    for name, keep in (("gt_consensus", gt_consensus), ("inliers", inliers)):
        row[f"registered_{name}"] = int(keep.sum()) >= 4 and registers(solve(_subset(corr, keep))[1])
    found = torch.zeros_like(gt_consensus) if estimate is None else (
        pixel_residuals(estimate, corr, intrinsics) < pixel_threshold)
    row["found_consensus"] = int(found.sum())
    row["protocol_error"] = None if estimate is None else pose_error(estimate, cloud_to_image)
    # the matches the found pose gathers that the GT pose rejects: where their points lie along the view ray
    offsets = depth_offsets(corr, cloud_to_image, depth, max_depth)
    row["depth_offset_gt_consensus_m"] = _nan_median(offsets[gt_consensus])
    row["depth_offset_pulled_m"] = _nan_median(offsets[found & ~gt_consensus])
    row["reason"] = None if row["registered_protocol"] else failure_reason(row, thresholds.rmse_m)
    return row


def failure_reason(row: dict[str, Any], rmse_m: float) -> str:
    """Why a failed pair failed, from its row of :func:`pair_limits` and RR's RMSE threshold (metres): the
    first of :data:`REASONS` that holds."""
    if row["gt_consensus"] < MIN_CONSENSUS:
        return "too_few"
    if not row["registered_gt_consensus"]:
        return "imprecise"
    if row["gt_consensus"] > row["found_consensus"]:
        return "search"
    near = row["rmse_protocol"] is not None and row["rmse_protocol"] < 2 * rmse_m
    return "biased" if near else "outliers"


def diagnose(ckpt: Path, max_pairs: int | None, ransac_iterations: int, commit: str,
             overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Every test pair's row of :func:`pair_limits` for one checkpoint, and their summary."""
    model = load_model_from_checkpoint(ckpt).eval()
    cfg = OmegaConf.merge(OmegaConf.create(model.run_config), OmegaConf.from_dotlist(list(overrides)))
    if max_pairs is not None:
        cfg.data.max_pairs.test = max_pairs
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("test")
    thresholds = get_thresholds({"inlier_m": cfg.protocol.inlier_m, "fmr_ratio": cfg.protocol.fmr_ratio,
                                 "rmse_m": cfg.protocol.rmse_m})
    pixel_threshold = float(cfg.protocol.ransac_px)
    max_depth = float(cfg.protocol.max_depth_m)
    pairs: list[dict[str, Any]] = []
    started = time.perf_counter()
    loader = datamodule.test_dataloader()
    with torch.no_grad():
        for batch in tqdm(loader, desc=ckpt.parent.parent.name or str(ckpt), unit="batch", leave=False):
            feats = model.encode(batch)
            coarse = model.coarse(batch, feats)
            assignment = model.fine(batch, feats, coarse)
            final = model.close_loop(batch, feats, assignment, training=False)[-1]
            corr = final.hinge.correspondences.detach()
            for b in range(batch.batch_size):
                row = pair_limits(corr.of_sample(b), batch.intrinsics[b], batch.depth[b], batch.cloud_to_image[b],
                                  batch.points_of(b), model.pose_solver, thresholds, pixel_threshold,
                                  ransac_iterations, max_depth)
                pairs.append({"pair_id": batch.pair_id[b], **row})
    record = summarize(ckpt, model.preset_name, (model.run_config or {}).get("seed"), pairs,
                       time.perf_counter() - started, ransac_iterations, commit)
    record["command"] += "".join(f" --set {override}" for override in overrides)
    return record


def _median(values: list[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def summarize(ckpt: Path, preset: str, seed: Any, pairs: list[dict[str, Any]], seconds: float,
              ransac_iterations: int, commit: str) -> dict[str, Any]:
    """RR of each pose, the failed pairs' reasons, and the medians of the registered and failed pairs."""
    count = max(len(pairs), 1)
    failed = [p for p in pairs if not p["registered_protocol"]]
    registered = [p for p in pairs if p["registered_protocol"]]

    def medians(rows: list[dict[str, Any]]) -> dict[str, Any]:
        keys = ("correspondences", "inliers", "gt_consensus", "found_consensus", "gt_consensus_spread_px",
                "inlier_radial_scale", "depth_offset_gt_consensus_m", "depth_offset_pulled_m")
        shifts = [r["protocol_error"]["camera_shift_m"] for r in rows if r.get("protocol_error")]
        shift = [_median([100 * s[axis] for s in shifts]) for axis in range(3)]
        return {"pairs": len(rows), **{key: _median([r[key] for r in rows]) for key in keys},
                "camera_shift_cm": shift if shifts else None}

    return {
        "checkpoint": str(ckpt),
        "preset": preset,
        "seed": seed,
        "num_pairs": len(pairs),
        "RR": {name: sum(p[f"registered_{name}"] for p in pairs) / count for name in POSES},
        "reasons": {reason: Counter(p["reason"] for p in failed)[reason] for reason in REASONS},
        "registered": medians(registered),
        "failed": medians(failed),
        "ransac_iterations": ransac_iterations,
        "seconds": seconds,
        "git_commit": commit,
        "machine": machine_info(),
        "command": f"python benchmarks/rr_limits.py {ckpt}",
        "pairs": pairs,
    }


def _pct(value: float) -> str:
    return f"{100 * value:.1f}"


def _num(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _scale(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _offsets(gt: float | None, pulled: float | None) -> str:
    return " / ".join("-" if v is None else f"{100 * v:+.1f}" for v in (gt, pulled))


def _shift(shift: list[float | None] | None) -> str:
    return "-" if shift is None else " / ".join("-" if v is None else f"{v:+.1f}" for v in shift)


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    """The records' tables: RR of each correspondence set and the failed pairs' reasons; the medians."""
    headers = ["checkpoint", "preset", "seed", "pairs"] + [f"RR {name} (%)" for name in POSES] + \
        [f"failed: {reason}" for reason in REASONS]
    rows = [[f"`{r['checkpoint']}`", r["preset"], r["seed"], r["num_pairs"],
             *(_pct(r["RR"][name]) for name in POSES), *(r["reasons"][reason] for reason in REASONS)]
            for r in records]
    side_headers = ["checkpoint", "side", "pairs", "correspondences", "inliers (5 cm)", "GT consensus",
                    "found consensus", "GT consensus spread px", "inliers' radial scale", "camera shift cm (x / y / z)",
                    "depth offset cm: GT consensus / pulled"]
    sides = [[f"`{r['checkpoint']}`", side, r[side]["pairs"], *(_num(r[side][key]) for key in (
              "correspondences", "inliers", "gt_consensus", "found_consensus", "gt_consensus_spread_px")),
              _scale(r[side].get("inlier_radial_scale")), _shift(r[side].get("camera_shift_cm")),
              _offsets(r[side].get("depth_offset_gt_consensus_m"), r[side].get("depth_offset_pulled_m"))]
             for r in records for side in ("registered", "failed")]
    commits = ", ".join(sorted({r["git_commit"] for r in records}))
    machines = "; ".join(sorted({r["machine"] for r in records}))
    text = [
        "# What limits RR",
        "",
        f"Written by `benchmarks/rr_limits.py` from `{NAME}.json`; do not edit. Its docstring defines each "
        "correspondence set and each reason a pair fails for. RR in %; GT consensus: the correspondences within "
        "the RANSAC threshold of their projection under the GT pose; found consensus: those within it under the "
        "pose RANSAC returned; camera shift: the median over the pairs of where RANSAC's camera centre sits from "
        "the GT one, in the GT camera's axes (x right, y down, z forward); radial scale: of the inliers' pixels "
        "about the principal point against their points' GT projections (`radial_scale`; below 1: nearer the "
        "centre); depth offset: a matched point's depth in the GT camera minus the query depth at its pixel "
        "(negative: in front of the surface), medians over the GT consensus and over the matches the found "
        f"pose gathers that the GT pose rejects (pulled). Commits {commits}; {machines}.",
        "",
        "`python benchmarks/rr_limits.py CKPT ...`",
        "",
        markdown_table(headers, rows),
        "",
        "Medians over the pairs the protocol registered and those it failed on:",
        "",
        markdown_table(side_headers, sides),
        "",
    ]
    path.write_text("\n".join(text))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--max-pairs", type=int, default=None, help="test pairs per checkpoint (default: all)")
    parser.add_argument("--ransac-iterations", type=int, default=50000, help="RANSAC iterations of every pose")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides of the stored config, e.g. data.max_pairs.test=null")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"folder of {NAME}.{{json,md}}")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    for ckpt in args.checkpoints:  # every one before the first is diagnosed: a typo must not cost a run
        if not ckpt.is_file():
            parser.error(f"{ckpt}: no such checkpoint")
    for override in args.overrides:
        if "=" not in override:
            parser.error(f"--set {override!r}: expected KEY=VALUE")
    commit = require_committed_code(args.allow_dirty, [args.out])
    records: list[dict[str, Any]] = []
    for ckpt in args.checkpoints:
        record = diagnose(ckpt, args.max_pairs, args.ransac_iterations, commit, args.overrides)
        records = append_record(args.out / f"{NAME}.json", record,
                                replaces=lambda r, path=str(ckpt): r.get("checkpoint") == path)
        print(f"{ckpt}: {record['num_pairs']} pairs in {record['seconds']:.0f} s, RR "
              + ", ".join(f"{name} {_pct(value)} %" for name, value in record["RR"].items()))
    write_markdown(records, args.out / f"{NAME}.md")
    print(f"wrote {args.out / NAME}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
