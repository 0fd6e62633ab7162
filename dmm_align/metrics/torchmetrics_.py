"""Registration metrics accumulated over an epoch as a ``torchmetrics.Metric``.

Aggregation (as the 2D3D-MATR / Diff2I2P tables): every metric is averaged over the pairs of a scene, and
``overall`` is the unweighted mean of the scene means. RRE / RTE are means over the *registered* pairs
(RR hit) of a scene, None for a scene without one; their overall value is the mean over the scenes that
have one. PIR is the mean over the pairs that have patches, None when no pair had any.

Beside the summary, every pair's own values are kept as a :class:`PairRow`
(:meth:`RegistrationMetrics.pair_rows`), the rows behind ``pairs.jsonl``: a comparison of two runs can then
resample pairs instead of comparing two overall numbers.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping
from dataclasses import replace
from typing import Any, TypedDict

import torch
import torchmetrics
from torch import Tensor
from torchmetrics.utilities import dim_zero_cat

from dmm_align.metrics.registration import (
    PairMetrics,
    Thresholds,
    evaluate_step,
    get_thresholds,
    preset_name,
)
from dmm_align.types import StepOutput

__all__ = ["METRIC_NAMES", "PairRow", "RegistrationSummary", "RegistrationMetrics", "pair_row", "scene_id"]

METRIC_NAMES: tuple[str, ...] = ("IR", "FMR", "RR", "PIR", "RRE_deg", "RTE_m")
"""Keys of ``overall`` and of each ``per_scene`` entry (which adds ``num_pairs``)."""

_VALUE_STATES: tuple[str, ...] = ("ir", "fmr", "rr", "pir", "rre", "rte", "rmse", "success", "num_corr")


def scene_id(name: str) -> int:
    """A stable integer id of a scene name (CRC-32), the same in every process."""
    return zlib.crc32(name.encode("utf-8"))


class RegistrationSummary(TypedDict):
    """Epoch summary, a plain dict (fractions in [0, 1]; metres; degrees).

    A dict rather than a dataclass: torchmetrics passes ``compute()``'s result through
    ``apply_to_collection``, which rejects frozen dataclasses, and the tasks read it with ``.get``.

    Keys:
        overall: ``{IR, FMR, RR, PIR, RRE_deg, RTE_m}``, unweighted means over scenes; None where undefined.
        per_scene: ``{scene: {IR, FMR, RR, PIR, RRE_deg, RTE_m, num_pairs}}``, scenes sorted by name.
        num_pairs: pairs evaluated.
        num_failed: pairs on which the pose solver failed.
        thresholds: ``{preset, inlier_m, fmr_ratio, rmse_m, max_depth_m, mask_invalid_depth}``.
        pose_source: solver that produced the evaluated poses ("ransac", ...), None when unknown.
        correspondences: which correspondences IR was measured on and the pose solved from (the last loop
            round's, after the hinge: ``"round L, after the hinge"``), None when unknown.
    """

    overall: dict[str, float | None]
    per_scene: dict[str, dict[str, Any]]
    num_pairs: int
    num_failed: int
    thresholds: dict[str, Any]
    pose_source: str | None
    correspondences: str | None


class PairRow(TypedDict):
    """One evaluated pair under one pose (a line of ``pairs.jsonl`` before the run's ``seed`` / ``step`` and
    the further poses are added; fractions in [0, 1], metres, degrees).

    Keys:
        pair_id, scene: the pair and its scene.
        IR: inlier ratio of the pair's correspondences.
        PIR: patch inlier ratio, None for matchers without patches.
        correspondences: correspondences the matcher predicted.
        patch_pairs: patch pairs the matcher predicted, None without patches.
        RMSE: registration RMSE (m) under the pose (the identity where the solver failed; inf: empty cloud).
        RRE_deg, RTE_m: rotation / translation error of the pose.
        registered: the pose succeeded and RMSE < the protocol's ``rmse_m`` (the pair's RR hit).
        pose_source: the solver of the pose ("ransac", "dpnp", ...), None when unknown.
    """

    pair_id: str
    scene: str
    IR: float
    PIR: float | None
    correspondences: int
    patch_pairs: int | None
    RMSE: float
    RRE_deg: float
    RTE_m: float
    registered: bool
    pose_source: str | None


def pair_row(pair: PairMetrics, pose_source: str | None = None) -> PairRow:
    """The :class:`PairRow` of an evaluated pair."""
    return PairRow(
        pair_id=pair.pair_id,
        scene=pair.scene,
        IR=pair.ir,
        PIR=pair.pir,
        correspondences=int(pair.num_correspondences),
        patch_pairs=pair.num_patch_pairs,
        RMSE=pair.rmse,
        RRE_deg=pair.rre_deg,
        RTE_m=pair.rte_m,
        registered=bool(pair.rr_hit),
        pose_source=pose_source,
    )


def _mean(values: Tensor) -> float | None:
    """Mean of the finite entries; None when there is none."""
    values = values[torch.isfinite(values)]
    return float(values.mean()) if values.numel() else None


def _mean_of(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None and math.isfinite(v)]
    return sum(kept) / len(kept) if kept else None


class RegistrationMetrics(torchmetrics.Metric):
    """IR / FMR / RR / PIR / RRE / RTE of every pair, summarized per scene and overall.

    Per-pair values are list states concatenated across processes (``dist_reduce_fx="cat"``), with the
    scene as a CRC-32 id; ``scene_names`` maps ids back to names and is merged across processes in
    :meth:`compute` (an id no process can name is shown as ``scene_<id>``). Each pair's :class:`PairRow`
    (with its pair id, which a tensor state cannot hold) is kept per process and gathered in
    :meth:`compute` the same way as ``scene_names``, in rank order (rank 0's rows first, each in update
    order); evaluation shares the pairs between processes without padding
    (:class:`~dmm_align.data.samplers.ShardSampler`), so the gathered rows hold every pair once.

    Args:
        thresholds: preset name (``"matr"``, ``"diff2i2p"``), a mapping or a :class:`Thresholds`.
        mask_invalid_depth: leave correspondences without valid depth out of IR instead of counting them as
            outliers.
        max_depth: query depths above this (metres) are invalid.
        pose_key: evaluate ``step.extra_poses[pose_key]`` instead of ``step.pose``.

    Example:
        >>> metric = RegistrationMetrics("matr")
        >>> # metric.update(step_output); summary = metric.compute(); summary["overall"]["RR"]
    """

    full_state_update = False
    higher_is_better = None  # IR/FMR/RR/PIR up, RRE/RTE down
    is_differentiable = False

    def __init__(
        self,
        thresholds: str | Thresholds | Mapping[str, float] = "matr",
        mask_invalid_depth: bool = False,
        max_depth: float = 6.0,
        pose_key: str | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.thresholds = get_thresholds(thresholds)
        self.mask_invalid_depth = bool(mask_invalid_depth)
        self.max_depth = float(max_depth)
        self.pose_key = pose_key
        self.scene_names: dict[int, str] = {}
        self.pose_sources: set[str] = set()
        self.correspondence_sources: set[str] = set()
        # this process's rows, and after compute() every process's (gathered); plain lists, not states:
        # torchmetrics syncs tensors only
        self._rows: list[PairRow] = []
        self._gathered_rows: list[PairRow] | None = None
        self.add_state("scene_ids", default=[], dist_reduce_fx="cat")
        for name in _VALUE_STATES:
            self.add_state(name, default=[], dist_reduce_fx="cat")

    def reset(self) -> None:
        super().reset()
        self.pose_sources = set()
        self.correspondence_sources = set()
        self._rows = []
        self._gathered_rows = None

    def update(self, step: StepOutput) -> None:  # type: ignore[override]
        """Evaluates every pair of ``step`` (see :func:`dmm_align.metrics.registration.evaluate_step`)."""
        if self.pose_key is not None:
            step = replace(step, pose=step.extra_poses[self.pose_key])
        if step.pose is None:
            raise ValueError("registration metrics need an evaluated pose (a training step solves none)")
        self.pose_sources.add(step.pose.source)
        self.correspondence_sources.add(f"round {step.rounds[-1].index}, after the hinge")
        pairs = evaluate_step(step, self.thresholds, self.mask_invalid_depth, self.max_depth)
        self.update_pairs(pairs, pose_source=step.pose.source)

    def update_pairs(self, pairs: list[PairMetrics], pose_source: str | None = None) -> None:
        """Adds already evaluated pairs; ``pose_source`` (the solver of their poses) goes into their rows."""
        if not pairs:
            return
        self._rows.extend(pair_row(pair, pose_source) for pair in pairs)
        self._gathered_rows = None
        ids = [scene_id(p.scene) for p in pairs]
        for index, pair in zip(ids, pairs):
            self.scene_names[index] = pair.scene
        columns = {
            "ir": [p.ir for p in pairs],
            "fmr": [float(p.fmr_hit) for p in pairs],
            "rr": [float(p.rr_hit) for p in pairs],
            "pir": [math.nan if p.pir is None else p.pir for p in pairs],
            "rre": [p.rre_deg for p in pairs],
            "rte": [p.rte_m for p in pairs],
            "rmse": [p.rmse for p in pairs],
            "success": [float(p.pose_success) for p in pairs],
            "num_corr": [float(p.num_correspondences) for p in pairs],
        }
        self.scene_ids.append(torch.tensor(ids, dtype=torch.long, device=self.device))
        for name, values in columns.items():
            getattr(self, name).append(torch.tensor(values, dtype=torch.float64, device=self.device))

    def _merge_scene_names(self) -> None:
        """Merges ``scene_names`` of all processes (compute runs on every rank, as the state sync does)."""
        dist = torch.distributed
        if not (self.sync_on_compute and dist.is_available() and dist.is_initialized()):
            return
        group = self.process_group
        if dist.get_world_size(group) < 2:
            return
        gathered: list[dict[int, str] | None] = [None] * dist.get_world_size(group)
        dist.all_gather_object(gathered, dict(self.scene_names), group=group)
        for names in gathered:
            self.scene_names.update(names or {})

    def _gather_rows(self) -> list[PairRow]:
        """Every process's rows, in rank order (this process's alone outside a multi-process group)."""
        dist = torch.distributed
        if not (self.sync_on_compute and dist.is_available() and dist.is_initialized()):
            return list(self._rows)
        group = self.process_group
        if dist.get_world_size(group) < 2:
            return list(self._rows)
        gathered: list[list[PairRow] | None] = [None] * dist.get_world_size(group)
        dist.all_gather_object(gathered, list(self._rows), group=group)
        return [row for rows in gathered for row in rows or []]

    def pair_rows(self) -> list[PairRow]:
        """Each evaluated pair's :class:`PairRow` since the last reset, of every process, in rank order and
        each rank's rows in update order. :meth:`compute` gathers them; when it has not run since the last
        update this gathers them itself (a collective under torch.distributed: call it on every rank)."""
        if self._gathered_rows is None:
            self._gathered_rows = self._gather_rows()
        return list(self._gathered_rows)

    def _threshold_dict(self) -> dict[str, Any]:
        return {
            "preset": preset_name(self.thresholds),
            **self.thresholds.to_dict(),
            "max_depth_m": self.max_depth,
            "mask_invalid_depth": self.mask_invalid_depth,
        }

    def compute(self) -> RegistrationSummary:
        """Per-scene means and their unweighted mean (see the module docstring); also gathers the pair rows
        (:meth:`pair_rows`)."""
        self._merge_scene_names()
        self._gathered_rows = self._gather_rows()
        source = ", ".join(sorted(self.pose_sources)) if self.pose_sources else None
        correspondences = "; ".join(sorted(self.correspondence_sources)) if self.correspondence_sources else None
        if isinstance(self.scene_ids, list) and not self.scene_ids:
            overall = {name: None for name in METRIC_NAMES}
            return RegistrationSummary(
                overall=overall,
                per_scene={},
                num_pairs=0,
                num_failed=0,
                thresholds=self._threshold_dict(),
                pose_source=source,
                correspondences=correspondences,
            )
        ids = dim_zero_cat(self.scene_ids)
        values = {name: dim_zero_cat(getattr(self, name)) for name in _VALUE_STATES}
        names = {int(i): self.scene_names.get(int(i), f"scene_{int(i)}") for i in torch.unique(ids).tolist()}
        per_scene: dict[str, dict[str, Any]] = {}
        for index, name in sorted(names.items(), key=lambda item: item[1]):
            mask = ids == index
            registered = mask & (values["rr"] > 0.5)
            per_scene[name] = {
                "IR": _mean(values["ir"][mask]),
                "FMR": _mean(values["fmr"][mask]),
                "RR": _mean(values["rr"][mask]),
                "PIR": _mean(values["pir"][mask]),
                "RRE_deg": _mean(values["rre"][registered]),
                "RTE_m": _mean(values["rte"][registered]),
                "num_pairs": int(mask.sum()),
            }
        overall = {key: _mean_of([scene[key] for scene in per_scene.values()]) for key in METRIC_NAMES}
        return RegistrationSummary(
            overall=overall,
            per_scene=per_scene,
            num_pairs=int(ids.numel()),
            num_failed=int((values["success"] < 0.5).sum()),
            thresholds=self._threshold_dict(),
            pose_source=source,
            correspondences=correspondences,
        )
