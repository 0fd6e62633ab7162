"""Compares two presets on the same test pairs with a paired bootstrap: is B - A beyond noise?

    python benchmarks/compare.py RUN_A [RUN_A2 ...] --vs RUN_B [RUN_B2 ...] [--metric RR|IR|FMR|PIR]
        [--pose protocol|dpnp] [--resamples 10000] [--seed 0] [--out result.json]
    python benchmarks/compare.py --detectable RUN_A RUN_A2 RUN_A3 [--metric RR] [--out result.json]

Each RUN is a run folder with the ``pairs.jsonl`` that the test epoch writes (``dmm-align train`` / ``eval``;
the file ``metrics.json`` names under ``pairs``); several folders on one side are several seeds of one preset.

**The statistic** of one run is its ``overall`` number as ``metrics.json`` defines it: the unweighted mean over
scenes of each scene's mean per-pair value. Per pair: RR = ``registered`` (0/1), IR = ``IR``, FMR =
``IR >= fmr_ratio`` (the run's ``metrics.json`` ``thresholds``), PIR = ``PIR`` (pairs without patches left
out, as in ``metrics.json``). ``--pose dpnp`` (any key of the lines' ``extra_poses``) takes ``registered``
from that pose; IR, FMR and PIR do not depend on the pose. A side's value is the mean over its seeds.

**The interval** of B - A is a percentile bootstrap (``--resamples`` replicates) of both sources of noise:

- pairs: each replicate draws the test pairs with replacement *within each scene* (every scene keeps its
  number of pairs, so the scene-mean statistic stays defined and the scenes stay those of the test set), and
  the *same* drawn pairs are used on both sides, so what the two presets share (hard pairs are hard for both)
  cancels in the difference;
- seeds: each replicate also draws each side's seeds with replacement, independently per side (the two
  presets were trained separately).

B - A "differs beyond noise" when the 95 % interval excludes 0. Pairs are matched by ``pair_id``; every run
must have the same pairs (a pair present on one side only is an error naming it). With one seed per side,
seed noise is not measured at all, and with few seeds it is underestimated (a bootstrap of S values has
(S - 1) / S of their variance), so an interval from one or two seeds per side is optimistic.

**--detectable** runs the same bootstrap under the null of two identical presets: from the S >= 3 seeds of
one preset, each replicate draws the pairs (within scenes, shared) and *two independent* sets of S seeds
with replacement, and takes the difference of the two seed-means on those pairs. The half-width of that
difference's 95 % interval is the smallest difference a comparison with S seeds per side on these pairs can
tell from noise, assuming the other preset's seeds spread like these: a true difference of that size is
detected about half the time, about 1.4 times it (``(1.96 + 0.84) / 1.96``) about 80 % of the time. Read it
as a lower bound: two draws from the same S seeds often share seeds, and two identical presets agree on
every pair's difficulty, while a real second preset disagrees on some pairs (which the shared pair draws
then do not cancel), so a comparison's own interval is usually wider.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

from dmm_align.metrics.report import PAIRS_FILE, iter_pairs_jsonl, read_metrics_json  # noqa: E402

__all__ = [
    "METRICS", "Run", "CompareError", "load_run", "per_pair_values", "aligned_values", "statistic",
    "bootstrap_statistics", "compare", "detectable", "main",
]

METRICS = ("RR", "IR", "FMR", "PIR")
PROTOCOL = "protocol"
# compared thresholds: the same pair can be registered under one protocol and not another
_PROTOCOL_KEYS = ("inlier_m", "fmr_ratio", "rmse_m", "max_depth_m", "mask_invalid_depth")
_CHUNK_VALUES = 4_000_000  # values gathered at once (seeds x replicates x pairs of a scene): ~32 MB float64


class CompareError(ValueError):
    """A run that cannot be compared: a missing file, a bad line, mismatched pairs or protocols."""


@dataclass(frozen=True)
class Run:
    """One run folder's test pairs.

    Attributes:
        folder: the run folder.
        pairs_file: its ``pairs.jsonl``.
        rows: ``[(line number, row)]`` of the pairs file, in file order.
        thresholds: ``metrics.json``'s ``thresholds``; None without a ``metrics.json``.
    """

    folder: Path
    pairs_file: Path
    rows: list[tuple[int, dict[str, Any]]]
    thresholds: dict[str, Any] | None

    @property
    def seed(self) -> int | None:
        """The run's seed (the lines' ``seed``; None when unknown)."""
        seeds = {row.get("seed") for _, row in self.rows}
        return seeds.pop() if len(seeds) == 1 else None


def load_run(folder: str | Path) -> Run:
    """Reads a run folder: its ``metrics.json`` (when there is one; schema 2 names the pairs file) and its
    pairs file (``pairs.jsonl`` without a ``metrics.json``).

    Raises:
        CompareError: no such folder, a schema-1 ``metrics.json`` (no pairs file), no pairs file, a bad line
            (named by file and line), or an empty pairs file.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CompareError(f"{folder}: no such run folder")
    metrics_path = folder / "metrics.json"
    thresholds, pairs_name = None, PAIRS_FILE
    if metrics_path.is_file():
        try:
            document = read_metrics_json(metrics_path)
        except (ValueError, OSError) as error:
            raise CompareError(str(error)) from None
        if "pairs" not in document:
            raise CompareError(f"{metrics_path}: schema {document['schema']}, no pairs file: rerun its test "
                               f"(dmm-align eval) with a version that writes {PAIRS_FILE}")
        thresholds, pairs_name = document["thresholds"], document["pairs"]
    pairs_file = folder / pairs_name
    try:
        rows = list(iter_pairs_jsonl(pairs_file))
    except (ValueError, OSError) as error:
        raise CompareError(str(error)) from None
    if not rows:
        raise CompareError(f"{pairs_file}: no pairs")
    return Run(folder, pairs_file, rows, thresholds)


def _fraction(run: Run, number: int, value: Any, name: str, nullable: bool) -> float:
    """A per-pair value as a float (NaN for an allowed null); raises CompareError naming file and line."""
    if value is None and nullable:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CompareError(f"{run.pairs_file}:{number}: {name} must be a finite number, got {value!r}")
    return float(value)


def _registered(run: Run, number: int, row: dict[str, Any], pose: str) -> float:
    """1.0 / 0.0: whether the pair is registered under ``pose`` ("protocol" or an ``extra_poses`` key)."""
    if pose == PROTOCOL:
        return float(row["registered"])
    extras = row.get("extra_poses") or {}
    if pose not in extras:
        have = ", ".join(sorted(extras)) or "none"
        raise CompareError(f"{run.pairs_file}:{number}: no extra pose {pose!r} (extra poses: {have})")
    value = extras[pose]["registered"]
    if not isinstance(value, bool):
        raise CompareError(f"{run.pairs_file}:{number}: extra_poses.{pose}.registered must be true or false, "
                           f"got {value!r}")
    return float(value)


def per_pair_values(run: Run, metric: str, pose: str = PROTOCOL) -> dict[str, tuple[str, float]]:
    """``{pair_id: (scene, value)}`` of one run: the per-pair ``metric`` (NaN: a PIR without patches).

    Raises:
        CompareError: a pair id twice in the file, a missing or non-numeric value (file and line named), or
            FMR of a run without ``metrics.json`` thresholds.
    """
    if metric not in METRICS:
        raise CompareError(f"unknown metric {metric!r}; metrics: {', '.join(METRICS)}")
    fmr_ratio = None
    if metric == "FMR":
        if run.thresholds is None or "fmr_ratio" not in run.thresholds:
            raise CompareError(f"{run.folder / 'metrics.json'}: FMR needs the run's fmr_ratio threshold "
                               "(metrics.json thresholds)")
        fmr_ratio = float(run.thresholds["fmr_ratio"])
    values: dict[str, tuple[str, float]] = {}
    first_line: dict[str, int] = {}
    for number, row in run.rows:
        pair_id = row["pair_id"]
        if pair_id in first_line:
            raise CompareError(f"{run.pairs_file}:{number}: pair {pair_id!r} again (first on line "
                               f"{first_line[pair_id]}); pairs are matched by pair_id")
        first_line[pair_id] = number
        if metric == "RR":
            value = _registered(run, number, row, pose)
        elif metric == "IR":
            value = _fraction(run, number, row["IR"], "IR", nullable=False)
        elif metric == "FMR":
            value = float(_fraction(run, number, row["IR"], "IR", nullable=False) >= fmr_ratio)
        else:
            value = _fraction(run, number, row["PIR"], "PIR", nullable=True)
        values[pair_id] = (str(row["scene"]), value)
    return values


def _check_protocols(runs: Sequence[Run]) -> None:
    """Raises CompareError when the runs' metrics.json thresholds differ (runs without one are not checked)."""
    known = [(run, {key: run.thresholds.get(key) for key in _PROTOCOL_KEYS}) for run in runs if run.thresholds]
    for run, protocol in known[1:]:
        if protocol != known[0][1]:
            raise CompareError(f"{run.folder} was evaluated with thresholds {protocol}, {known[0][0].folder} with "
                               f"{known[0][1]}: their pairs are not judged alike")


def _list_pairs(pair_ids: set[str], limit: int = 10) -> str:
    """Up to ``limit`` sorted pair ids, and how many more."""
    shown = sorted(pair_ids)[:limit]
    more = len(pair_ids) - len(shown)
    return ", ".join(shown) + (f" and {more} more" if more else "")


def aligned_values(
    sides: Sequence[Sequence[Run]], metric: str, pose: str = PROTOCOL
) -> tuple[list[str], list[str], list[np.ndarray]]:
    """Every run's per-pair values on one common, sorted pair order.

    Args:
        sides: one list of runs (seeds) per preset.
        metric, pose: see :func:`per_pair_values`.

    Returns:
        pair_ids: (N,) sorted.
        scenes: (N,) the scene of each pair (as the first run names it).
        values: per side, (S, N) float64, one row per run in the given order; NaN where undefined.

    Raises:
        CompareError: a pair missing from some run (naming those pairs and runs), or differing protocols.
    """
    runs = [run for side in sides for run in side]
    _check_protocols(runs)
    tables = [[per_pair_values(run, metric, pose) for run in side] for side in sides]
    reference_run, reference = sides[0][0], tables[0][0]
    for side_index, side in enumerate(tables):
        for run, table in zip(sides[side_index], side):
            only_here, only_there = set(table) - set(reference), set(reference) - set(table)
            if only_here or only_there:
                parts = []
                if only_here:
                    parts.append(f"only in {run.pairs_file}: {_list_pairs(only_here)}")
                if only_there:
                    parts.append(f"only in {reference_run.pairs_file}: {_list_pairs(only_there)}")
                raise CompareError("the runs were tested on different pairs; " + "; ".join(parts))
    pair_ids = sorted(reference)
    scenes = [reference[pair_id][0] for pair_id in pair_ids]
    values = [np.array([[table[pair_id][1] for pair_id in pair_ids] for table in side]) for side in tables]
    return pair_ids, scenes, values


def scene_strata(scenes: Sequence[str]) -> list[np.ndarray]:
    """The pair indices of each scene, scenes sorted by name: a list of (N_g,) int arrays."""
    labels = np.asarray(scenes)
    return [np.flatnonzero(labels == scene) for scene in sorted(set(scenes))]


def _scene_means(values: np.ndarray) -> np.ndarray:
    """(..., n) -> (...): the mean over the last axis of the finite entries; NaN where there is none."""
    finite = np.isfinite(values)
    counts = finite.sum(-1)
    sums = np.where(finite, values, 0.0).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def _mean_over_scenes(means: list[np.ndarray]) -> np.ndarray:
    """The unweighted mean of per-scene means (each of one shape), the undefined ones left out; NaN where
    every scene's is undefined (as ``metrics.json``'s overall)."""
    stacked = np.stack(means)  # (G, ...)
    return _scene_means(np.moveaxis(stacked, 0, -1))


def statistic(values: np.ndarray, strata: Sequence[np.ndarray]) -> np.ndarray:
    """Each run's overall number: the mean over scenes of each scene's mean per-pair value.

    Args:
        values: (S, N) per-pair values, NaN where undefined.
        strata: the pair indices of each scene (:func:`scene_strata`).

    Returns:
        (S,) float64; NaN for a run where no scene has a defined value.
    """
    return _mean_over_scenes([_scene_means(values[:, index]) for index in strata])


def bootstrap_statistics(
    values: Sequence[np.ndarray], strata: Sequence[np.ndarray], resamples: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """Each run's statistic under ``resamples`` draws of the pairs, within each scene with replacement; the
    same draws for every side (a paired bootstrap).

    Args:
        values: per side, (S, N) per-pair values.
        strata: the pair indices of each scene.
        resamples: R, the number of replicates.
        rng: the generator (its draws: per chunk of replicates, per scene, one (r, N_g) index array).

    Returns:
        per side, (S, R): the statistic of each run under each replicate.
    """
    widest = max(len(index) for index in strata) * max(side.shape[0] for side in values)
    chunk = max(1, min(resamples, _CHUNK_VALUES // max(widest, 1)))
    out = [np.empty((side.shape[0], resamples)) for side in values]
    for start in range(0, resamples, chunk):
        count = min(chunk, resamples - start)
        per_scene: list[list[np.ndarray]] = [[] for _ in values]
        for index in strata:
            drawn = index[rng.integers(0, len(index), size=(count, len(index)))]  # (r, N_g)
            for side, side_values in enumerate(values):
                per_scene[side].append(_scene_means(side_values[:, drawn]))  # (S, r)
        for side in range(len(values)):
            out[side][:, start:start + count] = _mean_over_scenes(per_scene[side])
    return out


def _seed_means(statistics: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(S, R) -> (R,): per replicate, the mean over S seeds drawn with replacement."""
    seeds, resamples = statistics.shape
    drawn = rng.integers(0, seeds, size=(resamples, seeds))  # (R, S)
    return np.take_along_axis(statistics.T, drawn, axis=1).mean(axis=1)


def _interval(samples: np.ndarray) -> tuple[float, float]:
    """The 95 % percentile interval of the finite samples."""
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        raise CompareError("the statistic is undefined on every resample (e.g. PIR of runs without patches)")
    low, high = np.percentile(samples, [2.5, 97.5])
    return float(low), float(high)


def _number(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def _side(runs: Sequence[Run], statistics: np.ndarray) -> dict[str, Any]:
    """A side's part of the result: its runs, seeds, per-seed statistic and their mean."""
    return {
        "runs": [str(run.folder) for run in runs],
        "seeds": [run.seed for run in runs],
        "per_seed": [_number(v) for v in statistics],
        "mean": _number(float(np.mean(statistics))),
    }


def compare(
    runs_a: Sequence[Run], runs_b: Sequence[Run], metric: str = "RR", pose: str = PROTOCOL,
    resamples: int = 10_000, seed: int = 0,
) -> dict[str, Any]:
    """B - A of ``metric`` with its 95 % paired bootstrap interval (see the module docstring).

    Returns:
        ``{metric, pose, num_pairs, num_scenes, resamples, seed, a, b, difference, interval, beyond_noise}``;
        ``a`` / ``b``: ``{runs, seeds, per_seed, mean}``; values are fractions (B - A in fraction units).
    """
    _, scenes, (values_a, values_b) = aligned_values([runs_a, runs_b], metric, pose)
    strata = scene_strata(scenes)
    stat_a, stat_b = statistic(values_a, strata), statistic(values_b, strata)
    if not (np.isfinite(stat_a).all() and np.isfinite(stat_b).all()):
        raise CompareError(f"{metric} is undefined for some run (e.g. PIR without patches)")
    rng = np.random.default_rng(seed)
    boot_a, boot_b = bootstrap_statistics([values_a, values_b], strata, resamples, rng)
    low, high = _interval(_seed_means(boot_b, rng) - _seed_means(boot_a, rng))
    return {
        "metric": metric, "pose": pose, "num_pairs": len(scenes), "num_scenes": len(strata),
        "resamples": resamples, "seed": seed, "a": _side(runs_a, stat_a), "b": _side(runs_b, stat_b),
        "difference": float(stat_b.mean() - stat_a.mean()), "interval": [low, high],
        "beyond_noise": bool(low > 0 or high < 0),
    }


def detectable(
    runs: Sequence[Run], metric: str = "RR", pose: str = PROTOCOL, resamples: int = 10_000, seed: int = 0,
) -> dict[str, Any]:
    """The smallest difference of ``metric`` that S seeds per side can tell from noise on these pairs: the
    half-width of the 95 % interval of the difference of two independent seed-draws of this one preset
    (the null of identical presets; see the module docstring).

    Returns:
        ``{metric, pose, num_pairs, num_scenes, resamples, seed, preset: {runs, seeds, per_seed, mean},
        null_interval, detectable}``.

    Raises:
        CompareError: fewer than 3 runs (seed noise cannot be estimated from fewer).
    """
    if len(runs) < 3:
        raise CompareError(f"--detectable needs at least 3 seeds of one preset, got {len(runs)}")
    _, scenes, (values,) = aligned_values([runs], metric, pose)
    strata = scene_strata(scenes)
    stats = statistic(values, strata)
    rng = np.random.default_rng(seed)
    (boot,) = bootstrap_statistics([values], strata, resamples, rng)
    low, high = _interval(_seed_means(boot, rng) - _seed_means(boot, rng))  # two independent seed draws
    return {
        "metric": metric, "pose": pose, "num_pairs": len(scenes), "num_scenes": len(strata),
        "resamples": resamples, "seed": seed, "preset": _side(runs, stats), "null_interval": [low, high],
        "detectable": (high - low) / 2,
    }


def _points(value: float | None, signed: bool = False) -> str:
    """A fraction in percent (points), one decimal."""
    if value is None:
        return "-"
    return f"{100 * value:+.1f}" if signed else f"{100 * value:.1f}"


def _describe_side(name: str, side: dict[str, Any]) -> str:
    seeds = ", ".join("?" if s is None else str(s) for s in side["seeds"])
    per_seed = " / ".join(_points(v) for v in side["per_seed"])
    return f"{name}: {_points(side['mean'])} % (seeds {seeds}: {per_seed}) from {', '.join(side['runs'])}"


def _header(result: dict[str, Any]) -> str:
    pose = "" if result["metric"] != "RR" else f", {result['pose']} pose"
    return (f"{result['metric']}{pose}: {result['num_pairs']} pairs in {result['num_scenes']} scene(s), "
            f"{result['resamples']} bootstrap resamples (seed {result['seed']})")


def format_compare(result: dict[str, Any]) -> str:
    """The printed summary of :func:`compare`."""
    low, high = result["interval"]
    verdict = "differs beyond noise" if result["beyond_noise"] else "within noise (the interval contains 0)"
    return "\n".join([
        _header(result),
        _describe_side("A", result["a"]),
        _describe_side("B", result["b"]),
        f"B - A: {_points(result['difference'], True)} points, 95 % interval "
        f"[{_points(low, True)}, {_points(high, True)}]: {verdict}",
    ])


def format_detectable(result: dict[str, Any]) -> str:
    """The printed summary of :func:`detectable`."""
    low, high = result["null_interval"]
    count = len(result["preset"]["runs"])
    return "\n".join([
        _header(result),
        _describe_side("preset", result["preset"]),
        f"two identical presets ({count} seeds each) differ within "
        f"[{_points(low, True)}, {_points(high, True)}] points (95 %): smallest detectable difference "
        f"{_points(result['detectable'])} points",
    ])


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="*", type=Path, help="run folders of preset A (one per seed)")
    parser.add_argument("--vs", nargs="+", type=Path, default=None, help="run folders of preset B (one per seed)")
    parser.add_argument("--detectable", nargs="+", type=Path, default=None,
                        help="3+ run folders (seeds) of one preset: the smallest detectable difference")
    parser.add_argument("--metric", choices=METRICS, default="RR")
    parser.add_argument("--pose", default=PROTOCOL,
                        help="'protocol' (the evaluated pose) or a key of the lines' extra_poses (dpnp); "
                             "RR only (IR, FMR, PIR do not depend on the pose)")
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap's generator")
    parser.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit code (2 with a message on stderr for a run it cannot compare)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.resamples < 1:
        parser.error("--resamples must be at least 1")
    if args.detectable is not None and (args.runs or args.vs):
        parser.error("--detectable takes the runs of one preset; give no RUN_A / --vs with it")
    if args.detectable is None and (not args.runs or not args.vs):
        parser.error("give RUN_A [RUN_A2 ...] --vs RUN_B [RUN_B2 ...], or --detectable RUN RUN2 RUN3")
    try:
        if args.detectable is not None:
            result = detectable([load_run(f) for f in args.detectable], args.metric, args.pose, args.resamples,
                                args.seed)
            text = format_detectable(result)
        else:
            runs_a, runs_b = [load_run(f) for f in args.runs], [load_run(f) for f in args.vs]
            result = compare(runs_a, runs_b, args.metric, args.pose, args.resamples, args.seed)
            text = format_compare(result)
    except CompareError as error:
        print(f"compare.py: {error}", file=sys.stderr)
        return 2
    print(text)
    if args.out is not None:
        write_json(args.out, result)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
