"""What the loop's refinement does on trained checkpoints: the same model with the refinement off and on.

    python benchmarks/refinement_effect.py CKPT [CKPT ...] [--max-pairs N]
    python benchmarks/refinement_effect.py CKPT --grid [--steps 1 2 4 8]
        [--starts 100 300 600 noise] [--set KEY=VALUE ...]

Per checkpoint, on its own test split (the data config stored in it, test-time sampling seeded with its
training seed, as ``dmm-align eval`` does), every pair runs encode, coarse and fine once, then the loop of
each variant of the same weights:

- ``off``: ``loop.iterations = 0``, the refinement never runs (the open-loop matcher);
- ``on``: the loop as the checkpoint was trained (its rounds, start timestep and steps);
- two diagnostics of the conditioning, one refinement round each on the trained settings (never results:
  they say what the denoiser reads): ``gt_cues``, the cues of the GT pose instead of the round's estimated
  pose (what the conditioning could carry with a right pose), and ``no_cues``, every cue zeroed (the state of
  no pose; a denoiser that ignores its cues gives ``on``'s numbers here);
- with ``--mutual``, ``off_mutual`` and ``on_mutual``: both with the mutual check in extraction (a point is
  kept for its surest pixel only, per patch pair), against ``off``;
- with ``--grid`` instead (and ``off``), one variant per start (``t=S``: the initial E noised to timestep S, SDEdit-style;
  ``noise``: pure noise at T) and step count N (N loop rounds, one DDIM step each).

For each variant and pair: IR, the correspondence count, RR of the protocol's PnP-RANSAC pose, and IR at a
matched count: the N highest-weight correspondences of the variant and of ``off``, N = the smaller of the two
counts, so a variant cannot raise its IR by keeping fewer matches. Against ``off``, per variant: the paired
differences of IR, count, RR and matched-count IR, with a 95 % bootstrap interval over the pairs (resampled
within each checkpoint, the same draws for both sides) and the checkpoints of one group (dataset and preset,
its seeds) drawn with replacement.

Appends one record per checkpoint to ``benchmarks/results/refinement_effect.json`` (replacing one of the same
checkpoint path) and rewrites ``refinement_effect.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT, add_allow_dirty, append_record, machine_info, markdown_table, require_committed_code,
)

from dmm_align.metrics.registration import THRESHOLD_PRESETS, correspondence_residuals, evaluate_pair  # noqa: E402
from dmm_align.models.base import HingeInput  # noqa: E402
from dmm_align.models.features import PairFeatures  # noqa: E402
from dmm_align.models.matching.fine import LocalAssignment  # noqa: E402
from dmm_align.models.module import RegistrationModule  # noqa: E402
from dmm_align.tasks import load_model_from_checkpoint  # noqa: E402
from dmm_align.types import Correspondences, PairBatch, PoseEstimate  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "refinement_effect"
METRICS = ("IR", "count", "RR", "IR_matched")


@dataclass(frozen=True)
class Variant:
    """One way to run the loop on a checkpoint's weights.

    Attributes:
        name: ``off``, ``on``, ``gt_cues``, ``no_cues``, or ``t=S/N`` / ``noise/N`` for the grid.
        override: keys of the stored model config to change (``model_override``).
        cues: ``estimated`` (the loop as built), ``gt`` or ``none``: one refinement round whose cues come from
            the GT pose, or from no pose.
    """

    name: str
    override: dict[str, Any]
    cues: str = "estimated"


def grid_variants(starts: list[str], steps: list[int]) -> list[Variant]:
    """The start timestep x step count grid.

    Example:
        >>> [v.name for v in grid_variants(["100", "noise"], [1, 2])]
        ['t=100/1', 't=100/2', 'noise/1', 'noise/2']
    """
    variants = []
    for start in starts:
        for count in steps:
            refinement: dict[str, Any] = {"num_steps": count}
            if start == "noise":
                refinement["from_noise"] = True
                name = f"noise/{count}"
            else:
                refinement.update(start_step=int(start), from_noise=False)
                name = f"t={int(start)}/{count}"
            variants.append(Variant(name, {"loop": {"iterations": count}, "refinement": refinement}))
    return variants


def top_weighted(corr: Correspondences, count: int) -> Correspondences:
    """The ``count`` highest-weight correspondences (all when there are fewer)."""
    if len(corr) <= count:
        return corr
    keep = torch.argsort(corr.weights, descending=True, stable=True)[:count]
    entries = None if corr.entries is None else corr.entries[keep]
    return Correspondences(corr.pixels[keep], corr.points[keep], corr.weights[keep], corr.batch_index[keep], entries)


def refine_once(model: RegistrationModule, batch: PairBatch, feats: PairFeatures, assignment: LocalAssignment,
                cues: str) -> Correspondences:
    """One refinement round on the initial assignment with the cues of the GT pose (``gt``) or of no pose
    (``none``), then extraction and the hinge (no pose solved): the final correspondences."""
    state = None
    if cues == "gt":
        solved = torch.ones(batch.batch_size, dtype=torch.bool, device=batch.cloud_to_image.device)
        state = model.geometry(PoseEstimate(batch.cloud_to_image, solved, "gt"), batch, assignment)
    refined = model.refinement(assignment, state, batch, feats).assignment
    correspondences = model.extraction(refined, batch)
    hinge = model.hinge(HingeInput(batch, feats, refined, correspondences, None, False, model.global_step))
    return hinge.correspondences


def shared_fraction(corr: Correspondences, reference: Correspondences) -> float | None:
    """The share of ``corr``'s (pixel, point) matches that ``reference`` also has (None when ``corr`` is
    empty): 1 when a refinement left the matches as they were."""
    if len(corr) == 0:
        return None
    def keys(c: Correspondences) -> set[tuple[float, ...]]:
        rows = torch.cat([c.pixels, c.points], dim=1).double().mul(1e4).round().tolist()
        return {tuple(r) for r in rows}
    return len(keys(corr) & keys(reference)) / len(corr)


def spread(corr: Correspondences, batch: PairBatch, b: int, inlier_m: float) -> dict[str, float | None]:
    """How the pair's matches spread, which decides whether IR carries into RR: the share of distinct 3D
    points among them, the inliers' count (3D residual under the GT pose below ``inlier_m``) and the inliers'
    RMS distance to their centroid in the image (pixels; None with fewer than two inliers)."""
    if len(corr) == 0:
        return {"distinct_points": None, "inliers": 0, "inlier_spread_px": None}
    residual, _ = correspondence_residuals(corr, batch.depth[b], batch.intrinsics[b], batch.cloud_to_image[b])
    inliers = corr.pixels[residual < inlier_m].double()
    distinct = torch.unique(corr.points, dim=0).shape[0] / len(corr)
    rms = None if len(inliers) < 2 else float((inliers - inliers.mean(0)).square().sum(1).mean().sqrt())
    return {"distinct_points": distinct, "inliers": int(len(inliers)), "inlier_spread_px": rms}


def _ir(batch: PairBatch, b: int, corr: Correspondences, thresholds: Any) -> float:
    return evaluate_pair(corr, batch.depth[b], batch.intrinsics[b], batch.cloud_to_image[b], batch.points_of(b),
                         None, thresholds).ir


def _pair_rows(model: RegistrationModule, batch: PairBatch, corr: Correspondences, ransac_iterations: int,
               thresholds: Any) -> list[dict[str, Any]]:
    """Per sample of the batch: its correspondences (kept for the matched count), IR, count and RR."""
    pose = model.pose_solver(corr.detach(), batch.intrinsics, batch.batch_size, iterations=ransac_iterations)
    rows = []
    for b in range(batch.batch_size):
        sample = corr.of_sample(b)
        estimate = pose.transform[b] if bool(pose.success[b]) else None
        metrics = evaluate_pair(sample, batch.depth[b], batch.intrinsics[b], batch.cloud_to_image[b],
                                batch.points_of(b), estimate, thresholds)
        rows.append({"pair_id": batch.pair_id[b], "IR": metrics.ir, "count": len(sample),
                     "RR": float(metrics.rr_hit), **spread(sample, batch, b, thresholds.inlier_m), "_corr": sample})
    return rows


def measure(ckpt: Path, variants: list[Variant], max_pairs: int | None, ransac_iterations: int,
            data_overrides: list[str]) -> dict[str, Any]:
    """Runs every variant on the checkpoint's test pairs; per variant, per pair the metrics of the module
    docstring. A checkpoint without refinement rounds runs ``off`` and ``on`` only (the same loop: a
    reference for its correspondences' spread)."""
    base = load_model_from_checkpoint(ckpt)
    if base.loop.iterations == 0:  # no refinement round: every variant would be ``off`` again
        variants = [v for v in variants if v.name in ("off", "on", "off_mutual")]
    built = {v.name: load_model_from_checkpoint(ckpt, model_override=v.override) if v.override else base
             for v in variants}
    cfg = OmegaConf.create(base.run_config)
    if data_overrides:
        cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(data_overrides))
    cfg.data.max_pairs.test = max_pairs  # None: every test pair, whatever the training run tested on
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("test")
    thresholds = THRESHOLD_PRESETS["matr"]
    pairs: dict[str, list[dict[str, Any]]] = {v.name: [] for v in variants}
    seconds = {v.name: 0.0 for v in variants}
    started = time.perf_counter()
    with torch.no_grad():
        for batch in datamodule.test_dataloader():
            feats = base.encode(batch)
            assignment = base.fine(batch, feats, base.coarse(batch, feats))
            for variant in variants:
                model = built[variant.name]
                tic = time.perf_counter()
                if variant.cues == "estimated":
                    corr = model.close_loop(batch, feats, assignment, training=False)[-1].hinge.correspondences
                else:
                    corr = refine_once(model, batch, feats, assignment, variant.cues)
                seconds[variant.name] += time.perf_counter() - tic
                pairs[variant.name].extend(_pair_rows(model, batch, corr, ransac_iterations, thresholds))
            _matched_ir(pairs, len(pairs["off"]) - batch.batch_size, thresholds, batch)
    for rows in pairs.values():
        for row in rows:
            row.pop("_corr", None)
    return {
        "checkpoint": str(ckpt),
        "dataset": str(cfg.data.get("name", "")),
        "preset": base.preset_name,
        "seed": cfg.get("seed"),
        "num_pairs": len(pairs["off"]),
        "variants": {v.name: {"override": v.override, "loop_seconds": seconds[v.name], "pairs": pairs[v.name]}
                     for v in variants},
        "ransac_iterations": ransac_iterations,
        "seconds": time.perf_counter() - started,
        "machine": machine_info(),
        "command": "python benchmarks/refinement_effect.py " + str(ckpt),
    }


def _matched_ir(pairs: dict[str, list[dict[str, Any]]], first: int, thresholds: Any, batch: PairBatch) -> None:
    """Fills ``IR_matched`` and ``IR_off_matched`` of the batch's rows (from index ``first`` on): each
    variant's and ``off``'s top-N by weight, N the smaller count of the two (None when N = 0)."""
    for rows in pairs.values():
        for b in range(batch.batch_size):
            row, off = rows[first + b], pairs["off"][first + b]
            row["shared_with_off"] = shared_fraction(row["_corr"], off["_corr"])
            count = min(row["count"], off["count"])
            if count == 0:
                row["IR_matched"] = row["IR_off_matched"] = None
                continue
            row["IR_matched"] = _ir(batch, b, top_weighted(row["_corr"], count), thresholds)
            row["IR_off_matched"] = _ir(batch, b, top_weighted(off["_corr"], count), thresholds)


# --- summaries ------------------------------------------------------------------------------------------

def _values(record: dict[str, Any], variant: str, metric: str) -> np.ndarray:
    """(N,) the variant's per-pair values of ``metric`` (NaN where undefined), ``off``'s matched IR for
    ``IR_off_matched``."""
    rows = record["variants"][variant]["pairs"]
    return np.array([np.nan if r.get(metric) is None else float(r[metric]) for r in rows])


def paired_difference(sides: list[tuple[np.ndarray, np.ndarray]], resamples: int = 10_000,
                      seed: int = 0) -> dict[str, float | None]:
    """The mean difference b - a over checkpoints of their per-pair means, with a 95 % bootstrap interval.

    Args:
        sides: per checkpoint, (a, b): (N,) per-pair values of the two sides on the same pairs (NaN:
            undefined, left out on both).

    Returns:
        ``{"a", "b", "delta", "low", "high"}``; None entries where nothing is defined.
    """
    rng = np.random.default_rng(seed)
    kept = [(a[np.isfinite(a) & np.isfinite(b)], b[np.isfinite(a) & np.isfinite(b)]) for a, b in sides]
    kept = [(a, b) for a, b in kept if a.size]
    if not kept:
        return {"a": None, "b": None, "delta": None, "low": None, "high": None}
    replicates = np.empty((len(kept), resamples))
    for i, (a, b) in enumerate(kept):
        drawn = rng.integers(0, a.size, size=(resamples, a.size))
        replicates[i] = (b[drawn] - a[drawn]).mean(axis=1)
    seeds = rng.integers(0, len(kept), size=(resamples, len(kept)))
    pooled = np.take_along_axis(replicates.T, seeds, axis=1).mean(axis=1)
    low, high = np.percentile(pooled, [2.5, 97.5])
    return {"a": float(np.mean([a.mean() for a, _ in kept])), "b": float(np.mean([b.mean() for _, b in kept])),
            "delta": float(np.mean([(b - a).mean() for a, b in kept])), "low": float(low), "high": float(high)}


def record_kind(record: dict[str, Any]) -> str:
    """``grid`` for a record of the start x steps grid (its variants are named ``t=S/N`` / ``noise/N``),
    ``main`` for one of off / on and the cue diagnostics."""
    return record.get("kind") or ("grid" if any("/" in name for name in record["variants"]) else "main")


def summarize(records: list[dict[str, Any]], kind: str = "main") -> list[dict[str, Any]]:
    """Per group (dataset, preset) of the records of ``kind`` and per variant other than ``off`` (for
    ``grid``: only the grid's): each metric's paired difference to ``off`` over the group's checkpoints."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in records:
        if record_kind(record) == kind:
            groups.setdefault((record["dataset"], record["preset"]), []).append(record)
    rows = []
    for (dataset, preset), members in sorted(groups.items()):
        names = [n for n in members[0]["variants"] if n != "off" and all(n in m["variants"] for m in members)
                 and (kind == "main" or "/" in n)]
        for name in names:
            row: dict[str, Any] = {"dataset": dataset, "preset": preset, "variant": name,
                                   "seeds": sorted(m["seed"] for m in members),
                                   "pairs": sum(m["num_pairs"] for m in members)}
            for metric in ("IR", "count", "RR"):
                row[metric] = paired_difference([(_values(m, "off", metric), _values(m, name, metric)) for m in members])
            row["IR_matched"] = paired_difference(
                [(_values(m, name, "IR_off_matched"), _values(m, name, "IR_matched")) for m in members])
            for metric in ("inliers", "inlier_spread_px", "distinct_points"):
                row[metric] = paired_difference([(_values(m, "off", metric), _values(m, name, metric)) for m in members])
            shared = np.concatenate([_values(m, name, "shared_with_off") for m in members])
            row["shared_with_off"] = float(np.nanmean(shared)) if np.isfinite(shared).any() else None
            rows.append(row)
    return rows


def _cell(stat: dict[str, float | None], scale: float, digits: int) -> str:
    if stat["delta"] is None:
        return "-"
    return (f"{scale * stat['a']:.{digits}f} -> {scale * stat['b']:.{digits}f} "
            f"({scale * stat['delta']:+.{digits}f} [{scale * stat['low']:+.{digits}f}, {scale * stat['high']:+.{digits}f}])")


def _main_table(records: list[dict[str, Any]]) -> str:
    headers = ["dataset", "preset", "variant", "seeds", "pairs", "IR % (off -> variant, delta [95 %])",
               "RR %", "IR % at matched count", "correspondences", "matches shared with off %", "inliers",
               "inliers' image spread (px)", "distinct points %"]
    rows = [[r["dataset"], r["preset"], r["variant"], "/".join(map(str, r["seeds"])), str(r["pairs"]),
             _cell(r["IR"], 100, 1), _cell(r["RR"], 100, 1), _cell(r["IR_matched"], 100, 1), _cell(r["count"], 1, 1),
             "-" if r["shared_with_off"] is None else f"{100 * r['shared_with_off']:.1f}",
             _cell(r["inliers"], 1, 1), _cell(r["inlier_spread_px"], 1, 0), _cell(r["distinct_points"], 100, 1)]
            for r in summarize(records, "main")]
    return markdown_table(headers, rows)


def mutual_comparison(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per group (dataset, preset) of main records that ran ``--mutual``: ``on_mutual`` minus ``off_mutual``
    (the refinement with the mutual check on both sides, so that the duplicates' share is the same), RR and
    IR with their paired intervals over the group's checkpoints."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in records:
        if record_kind(record) == "main" and {"off_mutual", "on_mutual"} <= set(record["variants"]):
            groups.setdefault((record["dataset"], record["preset"]), []).append(record)
    return [{"dataset": dataset, "preset": preset, "seeds": sorted(m["seed"] for m in members),
             "pairs": sum(m["num_pairs"] for m in members),
             **{metric: paired_difference([(_values(m, "off_mutual", metric), _values(m, "on_mutual", metric))
                                           for m in members]) for metric in ("RR", "IR")}}
            for (dataset, preset), members in sorted(groups.items())]


def _mutual_table(records: list[dict[str, Any]]) -> str:
    rows = [[r["dataset"], r["preset"], "/".join(map(str, r["seeds"])), str(r["pairs"]), _cell(r["RR"], 100, 1),
             _cell(r["IR"], 100, 1)] for r in mutual_comparison(records)]
    return markdown_table(["dataset", "preset", "seeds", "pairs", "RR % (off_mutual -> on_mutual)", "IR %"], rows)


def _grid_table(record: dict[str, Any]) -> str:
    """One checkpoint's grid: a row per start, a column per step count; each cell IR / RR (%) and the share
    of matches shared with off."""
    rows = {r["variant"]: r for r in summarize([record], "grid")}
    starts = list(dict.fromkeys(name.split("/")[0] for name in rows))
    steps = list(dict.fromkeys(int(name.split("/")[1]) for name in rows))
    off_ir = np.nanmean(_values(record, "off", "IR"))
    off_rr = np.nanmean(_values(record, "off", "RR"))

    def cell(row: dict[str, Any] | None) -> str:
        if row is None or row["IR"]["b"] is None:
            return "-"
        shared = "-" if row["shared_with_off"] is None else f"{100 * row['shared_with_off']:.0f}"
        return f"{100 * row['IR']['b']:.1f} / {100 * row['RR']['b']:.1f} ({shared})"

    body = [[start, *(cell(rows.get(f"{start}/{n}")) for n in steps)] for start in starts]
    caption = (f"`{record['checkpoint']}` ({record['dataset']}, `{record['preset']}`, seed {record['seed']}, "
               f"{record['num_pairs']} pairs); refinement off: IR {100 * off_ir:.1f} %, RR {100 * off_rr:.1f} %. "
               "Each cell: IR / RR (%) and, in brackets, the share of matches shared with off (%).")
    return caption + "\n\n" + markdown_table(["start \\ DDIM steps", *map(str, steps)], body)


def write_markdown(records: list[dict[str, Any]], path: Path | None = None) -> None:
    """Writes the records' tables to ``path`` (default ``benchmarks/results/refinement_effect.md``)."""
    commits = sorted({r["git_commit"] for r in records})
    text = [
        "# The refinement's effect: the same checkpoint with the refinement off and on",
        "",
        "`python benchmarks/refinement_effect.py CKPT ...` (its docstring says what each column is). Each "
        "cell: the mean with the refinement off (`loop.iterations=0`) -> with the variant, and the paired "
        "difference with its 95 % bootstrap interval over pairs and seeds. `on` is the loop as trained; "
        "`gt_cues` / `no_cues` (diagnostics, not results): one refinement round with the cues of the GT "
        "pose / with every cue zeroed. `off_mutual` / `on_mutual`: with the mutual check in extraction (each "
        "point kept for its surest pixel, per patch pair). IR at matched count compares each pair's N highest-weight "
        "correspondences of both, N the smaller count. Matches shared with off: the share of the variant's "
        "(pixel, point) matches that the refinement-off run also has (100: the refinement changed nothing). "
        "Inliers: correspondences within 5 cm under the GT pose; their image spread: RMS distance to their "
        "centroid (PnP needs inliers spread over the image); distinct points: the share of different 3D "
        "points. Commits: " + ", ".join(commits) + ".",
        "",
        _main_table(records),
        "",
    ]
    if mutual_comparison(records):
        text += ["## The refinement with the mutual check on both sides", "",
                 "`on_mutual` against `off_mutual` (not against `off`): what the refinement adds once both keep "
                 "each point once per patch pair.", "", _mutual_table(records), ""]
    grids = [r for r in records if record_kind(r) == "grid"]
    if grids:
        text += ["## Start timestep x DDIM steps", "",
                 "`python benchmarks/refinement_effect.py CKPT --grid`: `t=S` starts from the initial E noised to "
                 "timestep S (SDEdit), `noise` from pure noise at T; N DDIM steps = N loop rounds, the pose "
                 "re-solved between them.", ""]
        for record in grids:
            text += [_grid_table(record), ""]
    text += ["Checkpoints: " + ", ".join(f"`{r['checkpoint']}` ({record_kind(r)}, seed {r['seed']}, "
                                         f"{r['num_pairs']} pairs, {r['seconds']:.0f} s)" for r in records) + ".", ""]
    (path or RESULTS.with_suffix(".md")).write_text("\n".join(text))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="*", type=Path)
    parser.add_argument("--markdown-only", action="store_true",
                        help="rewrite refinement_effect.md from the records in refinement_effect.json, measuring nothing")
    parser.add_argument("--max-pairs", type=int, default=None, help="test pairs per checkpoint (default: all)")
    parser.add_argument("--ransac-iterations", type=int, default=50000, help="the protocol pose's RANSAC iterations")
    parser.add_argument("--grid", action="store_true",
                        help="run the start timestep x step count grid (with off) instead of off / on / the cue diagnostics")
    parser.add_argument("--mutual", action="store_true",
                        help="also off and on with the mutual check in extraction (each point kept once per patch pair)")
    parser.add_argument("--starts", nargs="+", default=["100", "300", "600", "noise"],
                        help="grid start timesteps ('noise': pure noise at T)")
    parser.add_argument("--steps", nargs="+", type=int, default=[1, 2, 4, 8], help="grid step counts")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE",
                        help="overrides of the stored run config, e.g. data.raw_root=/path (data only)")
    parser.add_argument("--out", type=Path, default=RESULTS.parent, help="where refinement_effect.{json,md} go")
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    out = args.out / RESULTS.name
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out DIR")
    if args.markdown_only:
        if not out.with_suffix(".json").is_file():
            parser.error(f"{out.with_suffix('.json')}: no records to write tables from")
        write_markdown(json.loads(out.with_suffix(".json").read_text()), out.with_suffix(".md"))
        print(f"wrote {out.with_suffix('.md')}")
        return 0
    if not args.checkpoints:
        parser.error("give at least one checkpoint (or --markdown-only)")
    for override in args.overrides:
        if not override.startswith("data.") or "=" not in override:
            parser.error(f"--set {override!r}: expected data.KEY=VALUE")
    for start in args.starts:
        if start != "noise" and not start.isdigit():
            parser.error(f"--starts {start!r}: expected a timestep or 'noise'")
    off = Variant("off", {"loop": {"iterations": 0}})
    if args.grid:
        variants = [off, *grid_variants(args.starts, args.steps)]
    else:
        variants = [off, Variant("on", {}), Variant("gt_cues", {}, "gt"), Variant("no_cues", {}, "none")]
        if args.mutual:
            mutual = {"extraction": {"mutual": True}}
            variants += [Variant("off_mutual", {"loop": {"iterations": 0}, **mutual}), Variant("on_mutual", mutual)]
    kind = "grid" if args.grid else "main"
    records: list[dict[str, Any]] = []
    for ckpt in args.checkpoints:
        if not ckpt.is_file():
            parser.error(f"{ckpt}: no such checkpoint")
        record = {"kind": kind, **measure(ckpt, variants, args.max_pairs, args.ransac_iterations, args.overrides),
                  "git_commit": commit}
        records = append_record(out.with_suffix(".json"), record,
                                replaces=lambda r, path=str(ckpt): r.get("checkpoint") == path and record_kind(r) == kind)
        print(f"{ckpt}: {record['num_pairs']} pairs, {len(variants)} variants in {record['seconds']:.0f} s")
    write_markdown(records, out.with_suffix(".md"))
    print(f"wrote {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
