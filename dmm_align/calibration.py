"""The confidence of a registration: P(registered | number of RANSAC inliers), fitted on validation pairs.

A calibration is a small plain-JSON file beside its checkpoint, ``<ckpt>.calibration.json`` (format
``dmm-align-register-calibration``, version 1). It is read with :func:`json.loads` and validated field by
field: loading it never runs code. :func:`dmm_align.register` reads it when present and reports
"uncalibrated" otherwise. ``scripts/calibrate_register.py CKPT`` writes it.

The model: a penalized logistic regression in ``x = log(1 + inliers)``,

    P(registered | inliers) = sigmoid(intercept + slope * log(1 + inliers)),   slope >= 0,

fitted on the validation pairs whose RANSAC returned a pose ("registered" = the RR criterion, RMSE over the
cloud below ``rmse_m``, 10 cm). A pair without a pose is never registered (the RR definition), so its
confidence is 0 and it does not enter the fit. The L2 penalty (``ridge``, on the standardized slope and on
the intercept at the mean of ``x``) keeps the fit finite when the few validation pairs are separable or all
of one kind.

The file also keeps the statistics of the checkpoint's training clouds (bounding-box diagonal, median
nearest-neighbour spacing, point count), which :func:`dmm_align.register` compares a user's cloud with.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmm_align.data.errors import DataError

__all__ = [
    "CALIBRATION_FORMAT",
    "CALIBRATION_VERSION",
    "CloudStats",
    "Calibration",
    "calibration_path",
    "fit_calibration",
    "read_calibration",
    "write_calibration",
    "file_sha256",
]

CALIBRATION_FORMAT = "dmm-align-register-calibration"
CALIBRATION_VERSION = 1
CALIBRATION_SUFFIX = ".calibration.json"


def calibration_path(checkpoint: str | Path) -> Path:
    """``<ckpt>.calibration.json`` beside the checkpoint (``last.ckpt`` -> ``last.ckpt.calibration.json``)."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.name + CALIBRATION_SUFFIX)


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file (ties a calibration to the checkpoint it was fitted on)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class CloudStats:
    """Percentiles (5, 50, 95) of per-cloud statistics of a set of clouds.

    Attributes:
        diagonal_m: bounding-box diagonal, metres.
        spacing_m: median nearest-neighbour distance, metres.
        num_points: number of points.
        num_clouds: how many clouds they were measured on.
    """

    diagonal_m: tuple[float, float, float]
    spacing_m: tuple[float, float, float]
    num_points: tuple[float, float, float]
    num_clouds: int

    @staticmethod
    def measure(clouds: Sequence[np.ndarray]) -> CloudStats:
        from dmm_align.inference import cloud_diagonal, cloud_spacing

        if not clouds:
            raise ValueError("CloudStats.measure needs at least one cloud")
        diagonals = [cloud_diagonal(c) for c in clouds]
        spacings = [cloud_spacing(c) for c in clouds]
        counts = [float(len(c)) for c in clouds]

        def pct(values: list[float]) -> tuple[float, float, float]:
            return tuple(round(float(v), 6) for v in np.percentile(values, [5, 50, 95]))  # type: ignore[return-value]

        return CloudStats(pct(diagonals), pct(spacings), pct(counts), len(clouds))


@dataclass(frozen=True)
class Calibration:
    """P(registered | RANSAC inliers) = sigmoid(intercept + slope * log(1 + inliers)).

    Attributes:
        intercept, slope: the logistic model in ``log(1 + inliers)`` (slope >= 0).
        rmse_m: the registration criterion it was fitted for (RMSE below this, metres).
        num_samples: registrations with a RANSAC pose the fit used (validation pairs x point-cap draws).
        num_registered: of those, how many were registered.
        num_failed: registrations without a pose (confidence 0 by definition; not in the fit).
        ridge: the L2 penalty of the fit.
        checkpoint_sha256: SHA-256 of the checkpoint it was fitted on ("" when unknown).
        source: what it was fitted on (dataset, split, checkpoint, command), for the record.
        fit: the fit's diagnostics on its own pairs (log-loss, Brier score, inlier range).
        reference_clouds: statistics of the training clouds (None when not measured).
    """

    intercept: float
    slope: float
    rmse_m: float
    num_samples: int
    num_registered: int
    num_failed: int = 0
    ridge: float = 1.0
    checkpoint_sha256: str = ""
    source: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)
    reference_clouds: CloudStats | None = None

    def probability(self, num_inliers: int | float, success: bool = True) -> float:
        """P(registered) of a registration with ``num_inliers`` RANSAC inliers; 0 without a pose."""
        if not success:
            return 0.0
        z = self.intercept + self.slope * math.log1p(max(float(num_inliers), 0.0))
        return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))

    def to_json(self) -> dict[str, Any]:
        payload = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION,
                   "model": "logistic: P = sigmoid(intercept + slope * log(1 + inliers)); 0 without a pose"}
        body = asdict(self)
        body["reference_clouds"] = None if self.reference_clouds is None else asdict(self.reference_clouds)
        payload.update(body)
        return payload

    @staticmethod
    def from_json(payload: Any, where: str | Path) -> Calibration:
        """Validates a parsed JSON object; a malformed one is a :class:`DataError` naming ``where``."""
        if not isinstance(payload, dict):
            raise DataError(where, "a calibration is a JSON object")
        if payload.get("format") != CALIBRATION_FORMAT:
            raise DataError(where, f"not a dmm-align register calibration (format {payload.get('format')!r})")
        if payload.get("version") != CALIBRATION_VERSION:
            raise DataError(where, f"calibration version {payload.get('version')!r} is not supported "
                                   f"(expected {CALIBRATION_VERSION})")

        def number(key: str, integer: bool = False) -> Any:
            value = payload.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise DataError(where, f"calibration field {key!r} must be a finite number, got {value!r}")
            if integer and int(value) != value:
                raise DataError(where, f"calibration field {key!r} must be an integer, got {value!r}")
            return int(value) if integer else float(value)

        slope = number("slope")
        if slope < 0:
            raise DataError(where, f"calibration slope must be >= 0, got {slope}")
        reference = payload.get("reference_clouds")
        stats = None
        if reference is not None:
            try:
                stats = CloudStats(
                    tuple(float(v) for v in reference["diagonal_m"]),  # type: ignore[arg-type]
                    tuple(float(v) for v in reference["spacing_m"]),  # type: ignore[arg-type]
                    tuple(float(v) for v in reference["num_points"]),  # type: ignore[arg-type]
                    int(reference["num_clouds"]),
                )
            except (KeyError, TypeError, ValueError) as error:
                raise DataError(where, f"calibration field 'reference_clouds' is malformed: {error!r}") from None
            if not all(len(v) == 3 for v in (stats.diagonal_m, stats.spacing_m, stats.num_points)):
                raise DataError(where, "calibration field 'reference_clouds' needs 3 percentiles per statistic")
        for key in ("source", "fit"):
            if not isinstance(payload.get(key, {}), dict):
                raise DataError(where, f"calibration field {key!r} must be an object")
        sha = payload.get("checkpoint_sha256", "")
        if not isinstance(sha, str):
            raise DataError(where, "calibration field 'checkpoint_sha256' must be a string")
        return Calibration(
            intercept=number("intercept"),
            slope=slope,
            rmse_m=number("rmse_m"),
            num_samples=number("num_samples", integer=True),
            num_registered=number("num_registered", integer=True),
            num_failed=number("num_failed", integer=True) if "num_failed" in payload else 0,
            ridge=number("ridge") if "ridge" in payload else 1.0,
            checkpoint_sha256=sha,
            source=dict(payload.get("source", {})),
            fit=dict(payload.get("fit", {})),
            reference_clouds=stats,
        )


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return np.where(z >= 0, 1.0 / (1.0 + np.exp(-np.abs(z))), np.exp(-np.abs(z)) / (1.0 + np.exp(-np.abs(z))))


def fit_calibration(
    num_inliers: Sequence[int],
    registered: Sequence[bool],
    success: Sequence[bool] | None = None,
    rmse_m: float = 0.1,
    ridge: float = 1.0,
    **metadata: Any,
) -> Calibration:
    """Fits P(registered | inliers) on validation pairs (see the module docstring).

    Args:
        num_inliers: RANSAC inliers per pair.
        registered: whether each pair's pose met the RR criterion.
        success: whether RANSAC returned a pose per pair (None: all did); pairs without one are left out.
        rmse_m: the criterion ``registered`` was measured with (recorded).
        ridge: L2 penalty on the standardized slope and the centred intercept.
        metadata: further :class:`Calibration` fields (``source``, ``checkpoint_sha256``, ``reference_clouds``).

    Raises:
        ValueError: no pair with a pose, or inconsistent lengths.
    """
    inliers = np.asarray(num_inliers, dtype=np.float64)
    labels = np.asarray(registered, dtype=bool)
    posed = np.ones(len(inliers), dtype=bool) if success is None else np.asarray(success, dtype=bool)
    if not (len(inliers) == len(labels) == len(posed)):
        raise ValueError("num_inliers, registered and success need one entry per pair")
    if (labels & ~posed).any():
        raise ValueError("a pair without a pose cannot be registered")
    x, y = np.log1p(np.maximum(inliers[posed], 0.0)), labels[posed].astype(np.float64)
    if len(x) == 0:
        raise ValueError("no validation pair with a RANSAC pose: nothing to calibrate on")
    mean, scale = float(x.mean()), float(x.std()) or 1.0
    u = (x - mean) / scale
    theta = np.zeros(2)  # centred intercept, standardized slope
    design = np.stack([np.ones_like(u), u], axis=1)
    for _ in range(100):  # Newton steps on the penalized log-likelihood (concave)
        p = _sigmoid(design @ theta)
        gradient = design.T @ (y - p) - ridge * theta
        hessian = -(design.T * (p * (1 - p))) @ design - ridge * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        theta = theta - step
        if theta[1] < 0:  # more inliers never lower the confidence: slope 0, refit the intercept alone
            theta[1] = 0.0
            for _ in range(100):
                p = _sigmoid(np.full_like(u, theta[0]))
                step0 = float((y - p).sum() - ridge * theta[0]) / float(-(p * (1 - p)).sum() - ridge)
                theta[0] -= step0
                if abs(step0) < 1e-10:
                    break
            break
        if np.abs(step).max() < 1e-10:
            break
    slope = float(theta[1] / scale)
    intercept = float(theta[0] - slope * mean)
    p = _sigmoid(intercept + slope * x)
    eps = 1e-12
    fit = {
        "log_loss": round(float(-(y * np.log(p + eps) + (1 - y) * np.log(1 - p + eps)).mean()), 6),
        "brier": round(float(((p - y) ** 2).mean()), 6),
        "inliers_min": int(inliers[posed].min()),
        "inliers_median": float(np.median(inliers[posed])),
        "inliers_max": int(inliers[posed].max()),
    }
    return Calibration(
        intercept=round(intercept, 8),
        slope=round(slope, 8),
        rmse_m=float(rmse_m),
        num_samples=int(len(x)),
        num_registered=int(y.sum()),
        num_failed=int((~posed).sum()),
        ridge=float(ridge),
        fit=fit,
        **metadata,
    )


def write_calibration(path: str | Path, calibration: Calibration) -> Path:
    """Writes the calibration as plain JSON (atomically: a temporary sibling, then a rename)."""
    from dmm_align.data.index import write_json_atomic

    path = Path(path)
    write_json_atomic(path, calibration.to_json())
    return path


def read_calibration(path: str | Path) -> Calibration:
    """Reads and validates a calibration file (plain JSON; no code runs). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "calibration file not found")
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataError(path, f"calibration is not valid JSON: {error}") from None
    return Calibration.from_json(payload, path)


# ---------------------------------------------------------------------------------------------------------
# register() on a dataset's pairs, against their ground truth


def register_records(
    model: Any,
    records: Sequence[Any],
    calibration: Calibration | None = None,
    rmse_m: float = 0.1,
    progress: Any = None,
    seeds: Sequence[int | str] = (0,),
    data_seed: int = 0,
) -> list[dict[str, Any]]:
    """Runs :func:`dmm_align.register` on each pair's files (image file, cloud file, intrinsics: as a user
    gives them) and compares the pose with the pair's ground truth.

    Registered = the RR criterion: RMSE of the cloud (all points of the pair's cloud file) under the estimate
    against the ground truth below ``rmse_m``; a failed registration is the identity and never registered.

    Args:
        seeds: seeds of the random point cap, one run per pair and seed; ``"eval"`` is the draw ``dmm-align
            eval`` makes for the pair at position i of ``records`` (``[data_seed, i, 0]``).
        data_seed: ``data.seed`` of the config, for ``"eval"``.

    Returns:
        One row per pair and seed: pair_id, seed, success, num_inliers, num_correspondences, inlier_ratio,
        rmse_m, rotation_error_deg, translation_error_m (NaN without a pose), registered, confidence, seconds.
    """
    import time

    import torch

    from dmm_align.geometry.se3 import rotation_error_deg, translation_error
    from dmm_align.inference import read_cloud_file, register
    from dmm_align.metrics.registration import registration_rmse

    rows = []
    for seed in seeds:
        if isinstance(seed, str) and seed != "eval":
            raise ValueError(f"a seed is an integer or 'eval', got {seed!r}")
        for number, record in enumerate(records):
            draw = [int(data_seed), number, 0] if seed == "eval" else int(seed)
            started = time.perf_counter()
            result = register(record.image_file, record.cloud_file, record.intrinsics, model,
                              calibration=calibration if calibration is not None else False, seed=draw)
            seconds = time.perf_counter() - started
            estimate = torch.from_numpy(result.transform)
            reference = torch.from_numpy(np.asarray(record.cloud_to_image, dtype=np.float64))
            points = torch.from_numpy(read_cloud_file(record.cloud_file))
            rmse = registration_rmse(points, estimate if result.success else None, reference)
            rre = float(rotation_error_deg(estimate, reference)) if result.success else float("nan")
            rte = float(translation_error(estimate, reference)) if result.success else float("nan")
            rows.append({
                "pair_id": record.pair_id,
                "seed": seed,
                "success": result.success,
                "num_inliers": result.num_inliers,
                "num_correspondences": result.num_correspondences,
                "inlier_ratio": round(result.inlier_ratio, 6),
                "rmse_m": round(rmse, 6),
                "rotation_error_deg": round(rre, 4),
                "translation_error_m": round(rte, 6),
                "registered": bool(result.success and rmse < rmse_m),
                "confidence": None if result.confidence is None else round(result.confidence, 6),
                "seconds": round(seconds, 3),
            })
            if progress is not None:
                progress(len(rows) - 1, record, rows[-1])
    return rows


def _datamodule(run_config: dict[str, Any], overrides: Sequence[str] = ()) -> Any:
    """The DataModule of a checkpoint's stored config, with ``key=value`` overrides of its ``data`` node."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"data": run_config["data"]})
    dotlist = []
    for override in overrides:
        key, sep, value = override.partition("=")
        if not sep or not key:
            raise ValueError(f"an override is data.KEY=VALUE, got {override!r}")
        dotlist.append(f"{key if key.startswith('data.') else 'data.' + key}={value}")
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(dotlist))
    return instantiate(cfg.data, _convert_="partial")


def training_cloud_stats(records: Sequence[Any]) -> CloudStats:
    """Statistics of the distinct cloud files of ``records`` (the training fragments)."""
    from dmm_align.inference import read_cloud_file

    files = sorted({Path(r.cloud_file) for r in records})
    return CloudStats.measure([read_cloud_file(f) for f in files])


def calibrate_checkpoint(
    checkpoint: str | Path,
    split: str = "val",
    max_pairs: int | None | str = "config",
    data_overrides: Sequence[str] = (),
    ridge: float = 1.0,
    out: str | Path | None = None,
    progress: Any = None,
    seeds: Sequence[int | str] = (0, 1, 2, 3),
) -> tuple[Calibration, list[dict[str, Any]], Path]:
    """Fits the confidence of a checkpoint on its validation pairs and writes ``<ckpt>.calibration.json``.

    Args:
        checkpoint: the checkpoint; its stored config names the dataset (``run_config["data"]``).
        split: the pairs to fit on (``val``).
        max_pairs: ``"config"``: the stored config's ``data.max_pairs[split]``; None: every pair; N: N pairs
            evenly spaced.
        data_overrides: ``data.KEY=VALUE`` overrides of the stored data config (e.g. moved folders).
        ridge: the fit's L2 penalty.
        seeds: point-cap draws per pair (see :func:`register_records`): the pose depends on which points
            the cap keeps, so several draws per pair sample what a user's single draw may give.
        out: where to write (default ``<ckpt>.calibration.json``).

    Returns:
        The calibration, the per-pair rows it was fitted on, and the file written.
    """
    from dmm_align.inference import InputSettings, load_registration_model

    checkpoint = Path(checkpoint)
    model = load_registration_model(checkpoint)
    settings = InputSettings.from_run_config(model.run_config)
    datamodule = _datamodule(model.run_config, data_overrides)
    if max_pairs != "config":
        datamodule.max_pairs = {**datamodule.max_pairs, split: max_pairs}
    records = datamodule.records(split)
    rmse_m = float((model.run_config.get("protocol") or {}).get("rmse_m", 0.1))
    rows = register_records(model, records, None, rmse_m, progress, seeds,
                            int(model.run_config["data"].get("seed", 0) or 0))
    try:
        reference = training_cloud_stats(datamodule.records("train"))
    except DataError:
        reference = None
    calibration = fit_calibration(
        [r["num_inliers"] for r in rows], [r["registered"] for r in rows], [r["success"] for r in rows],
        rmse_m=rmse_m, ridge=ridge, checkpoint_sha256=file_sha256(checkpoint), reference_clouds=reference,
        source={
            "checkpoint": str(checkpoint),
            "dataset": str(model.run_config["data"].get("name")),
            "split": split,
            "num_pairs": len(records),
            "seeds": list(seeds),
            "pair_ids": [r.pair_id for r in records],
            "criterion": f"RMSE < {rmse_m:g} m over the pair's cloud (RR)",
            "point_cap": settings.point_cap,
        },
    )
    path = write_calibration(out if out is not None else calibration_path(checkpoint), calibration)
    return calibration, rows, path
