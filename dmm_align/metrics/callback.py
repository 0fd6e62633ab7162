"""Lightning callback that evaluates the registration protocol on validation and test steps."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import torch

from dmm_align.metrics.registration import THRESHOLD_PRESETS, get_thresholds
from dmm_align.metrics.report import (
    EXTRA_POSE_METRICS,
    EXTRA_POSE_PAIR_KEYS,
    PAIRS_FILE,
    write_metrics_json,
    write_metrics_markdown,
    write_pairs_jsonl,
)
from dmm_align.metrics.torchmetrics_ import PairRow, RegistrationMetrics, RegistrationSummary
from dmm_align.types import StepOutput

__all__ = ["RegistrationMetricsCallback"]


class RegistrationMetricsCallback(L.Callback):
    """Accumulates :class:`RegistrationMetrics` per stage from the :class:`StepOutput` that the module's
    ``validation_step`` / ``test_step`` return, and logs ``{stage}/{IR,FMR,RR,PIR,RRE_deg,RTE_m}`` at epoch
    end (PIR, RRE and RTE only when defined). The last summary of each stage is kept in :attr:`summaries`
    (``"val"``, ``"test"``; the sanity-check run goes to ``"sanity_check"``). After the test epoch,
    ``pairs.jsonl``, ``metrics.json`` (schema 2, naming ``pairs.jsonl``) and ``metrics.md`` are written into
    ``write_dir`` (rank 0) when it is set.

    ``pairs.jsonl`` has one line per test pair (:func:`~dmm_align.metrics.report.write_pairs_jsonl`): its
    :class:`~dmm_align.metrics.torchmetrics_.PairRow` under the protocol pose, the run's ``seed``
    (``pl_module.run_config["seed"]``, null without one), the trainer's ``global_step`` and, per further
    pose, its RMSE / RRE / RTE / registered. Under torch.distributed every rank's rows are gathered (with the
    metric states, in :meth:`RegistrationMetrics.compute`) and rank 0 writes them all; the rows of the last
    test epoch are kept in :attr:`test_pairs`. Validation epochs write no pairs.

    Every further pose of the step outputs (``StepOutput.extra_poses``, e.g. the hinge's DPnP pose under
    ``"dpnp"``) is evaluated beside the protocol pose by its own :class:`RegistrationMetrics`, created on the
    first step output of an epoch that has the key; it logs ``{stage}/{RR,RRE_deg,RTE_m}_{key}`` (IR, FMR
    and PIR do not depend on the pose), its summary is kept in :attr:`extra_summaries` (``[stage][key]``,
    :meth:`summary_for`) and the test epoch writes it into ``metrics.json`` under ``extra_poses``. Every step
    output of a stage's epoch must carry the same keys, so that each pose is measured on the same pairs.

    The steps' diagnostics (``StepOutput.diagnostics``, e.g. ``fine_top1``) are averaged over the pairs of
    the epoch, each over the pairs where it is finite (summed over ranks); the means are kept in
    :attr:`diagnostics` (``[stage]``) and the test epoch writes them into ``metrics.json`` under
    ``diagnostics``.

    Args:
        thresholds: a threshold preset name (``"matr"``, ``"diff2i2p"``) or ``{inlier_m, fmr_ratio, rmse_m}``
            (the config passes the ``protocol`` node's).
        mask_invalid_depth: leave correspondences without valid query depth out of IR (default: outliers).
        write_dir: folder for the test-stage ``metrics.json`` / ``metrics.md``; nothing is written when None.
        max_depth: query depths above this (metres) are invalid.
        pose_key: evaluate ``StepOutput.extra_poses[pose_key]`` instead of ``StepOutput.pose`` (that key is
            then the main pose and not reported again among the further poses).
    """

    def __init__(
        self,
        thresholds: str | Mapping[str, float] = "matr",
        mask_invalid_depth: bool = False,
        write_dir: str | None = None,
        max_depth: float = 6.0,
        pose_key: str | None = None,
    ) -> None:
        super().__init__()
        if isinstance(thresholds, str) and thresholds not in THRESHOLD_PRESETS:
            presets = ", ".join(sorted(THRESHOLD_PRESETS))
            raise KeyError(f"unknown threshold preset {thresholds!r}; presets: {presets}")
        self.thresholds = get_thresholds(thresholds)
        self.mask_invalid_depth = bool(mask_invalid_depth)
        self.write_dir = None if write_dir is None else Path(write_dir)
        self.max_depth = float(max_depth)
        self.pose_key = pose_key
        self.summaries: dict[str, RegistrationSummary] = {}
        self.extra_summaries: dict[str, dict[str, RegistrationSummary]] = {}
        self.test_pairs: list[dict[str, Any]] = []  # the pairs.jsonl rows of the last test epoch
        self.diagnostics: dict[str, dict[str, float | None]] = {}
        # per stage, per diagnostic: [sum over pairs, pairs where it was finite] of the running epoch
        self._diagnostic_sums: dict[str, dict[str, list[float]]] = {}
        self._metrics: dict[str, RegistrationMetrics] = {}
        # per stage, one metric per further pose key; kept across epochs (reset at each epoch end like the
        # main one), so "seen this epoch" is a metric with updates
        self._extra_metrics: dict[str, dict[str, RegistrationMetrics]] = {}

    def summary_for(self, stage: str, pose_key: str | None = None) -> RegistrationSummary:
        """The last summary of ``stage`` ("val", "test" or "sanity_check"): of the main pose, or of the
        further pose ``pose_key`` (a key of ``StepOutput.extra_poses``)."""
        if stage not in self.summaries:
            have = ", ".join(sorted(self.summaries)) or "none"
            raise KeyError(f"no registration summary for stage {stage!r}; have: {have}")
        if pose_key is None:
            return self.summaries[stage]
        extras = self.extra_summaries.get(stage, {})
        if pose_key not in extras:
            have = ", ".join(sorted(extras)) or "none"
            raise KeyError(f"no registration summary of the pose {pose_key!r} for stage {stage!r}; "
                           f"have: {have}")
        return extras[pose_key]

    def _new_metric(self, pose_key: str | None) -> RegistrationMetrics:
        return RegistrationMetrics(self.thresholds, self.mask_invalid_depth, self.max_depth, pose_key)

    @staticmethod
    def _on_device(metric: RegistrationMetrics, pl_module: L.LightningModule) -> RegistrationMetrics:
        if metric.device != pl_module.device:
            metric.to(pl_module.device)
        return metric

    def _metric(self, stage: str, pl_module: L.LightningModule) -> RegistrationMetrics:
        if stage not in self._metrics:
            self._metrics[stage] = self._new_metric(self.pose_key)
        return self._on_device(self._metrics[stage], pl_module)

    def _extra_keys(self, outputs: StepOutput) -> list[str]:
        """The further pose keys of a step output, sorted (every rank then computes them in one order)."""
        return sorted(key for key in outputs.extra_poses if key != self.pose_key)

    def _check_extra_keys(self, stage: str, keys: list[str], steps_so_far: int) -> None:
        """Raises ValueError when a step output's further poses differ from the earlier ones of the epoch:
        a pose measured on fewer pairs than the protocol pose would not be comparable with it."""
        seen = {key for key, metric in self._extra_metrics.get(stage, {}).items() if metric.update_count > 0}
        missing = sorted(seen - set(keys))
        if missing:
            raise ValueError(
                f"a {stage} step output has no extra pose {', '.join(map(repr, missing))} although "
                f"earlier step outputs of this {stage} epoch had it (its extra_poses keys: "
                f"{', '.join(keys) or 'none'}); every step of an epoch must return the same extra poses"
            )
        late = sorted(set(keys) - seen)
        if late and steps_so_far > 0:
            raise ValueError(
                f"a {stage} step output has the extra pose {', '.join(map(repr, late))} that the "
                f"{steps_so_far} earlier step output(s) of this {stage} epoch did not have; every step of "
                f"an epoch must return the same extra poses"
            )

    def _update(self, stage: str, pl_module: L.LightningModule, outputs: Any) -> None:
        if not isinstance(outputs, StepOutput):
            raise TypeError(
                f"RegistrationMetricsCallback needs the {stage} step to return a StepOutput; "
                f"got {type(outputs).__name__}"
            )
        main = self._metric(stage, pl_module)
        keys = self._extra_keys(outputs)
        self._check_extra_keys(stage, keys, main.update_count)  # before any update: no half-counted step
        main.update(outputs)
        self._add_diagnostics(stage, outputs)
        extras = self._extra_metrics.setdefault(stage, {})
        for key in keys:
            if key not in extras:
                extras[key] = self._new_metric(key)
            self._on_device(extras[key], pl_module).update(outputs)

    def _add_diagnostics(self, stage: str, outputs: StepOutput) -> None:
        """Adds a step's diagnostics, each a mean over its batch, weighted by the batch size."""
        sums = self._diagnostic_sums.setdefault(stage, {})
        size = outputs.batch.batch_size
        for name, value in outputs.diagnostics.items():
            entry = sums.setdefault(name, [0.0, 0])
            value = float(value)
            if math.isfinite(value):
                entry[0] += value * size
                entry[1] += size

    def _finish_diagnostics(self, stage: str, trainer: L.Trainer) -> dict[str, float | None]:
        """``{name: mean over the epoch's pairs}`` (None where never finite), summed over ranks; resets."""
        sums = self._diagnostic_sums.pop(stage, {})
        means: dict[str, float | None] = {}
        strategy = getattr(trainer, "strategy", None) if getattr(trainer, "world_size", 1) > 1 else None
        for name in sorted(sums):  # the same order on every rank: one reduce per name
            totals = torch.tensor(sums[name], dtype=torch.float64)
            if strategy is not None:
                totals = strategy.reduce(totals.to(strategy.root_device), reduce_op="sum").cpu()
            total, count = totals.tolist()
            means[name] = total / count if count > 0 else None
        return means

    def _finish(
        self, stage: str, trainer: L.Trainer, pl_module: L.LightningModule
    ) -> RegistrationSummary | None:
        metric = self._metrics.get(stage)
        if metric is None or metric.update_count == 0:
            return None
        summary = metric.compute()
        rows = metric.pair_rows()  # gathered by compute on every rank: no further collective here
        metric.reset()
        extras, extra_rows = self._finish_extras(stage)
        slot = "sanity_check" if trainer.sanity_checking else stage
        self.diagnostics[slot] = self._finish_diagnostics(stage, trainer)
        self.summaries[slot] = summary
        # replaced as a whole: a pose the model no longer returns must not linger from an earlier epoch
        self.extra_summaries[slot] = extras
        if slot == "test":
            self.test_pairs = pairs_file_rows(rows, extra_rows, _run_seed(pl_module), _weights_step(trainer, pl_module))
        logs = {f"{stage}/{name}": value for name, value in summary["overall"].items() if value is not None}
        logs |= _extra_logs(stage, extras)
        if logs:
            pl_module.log_dict(logs, sync_dist=True)
        return summary

    def _finish_extras(
        self, stage: str
    ) -> tuple[dict[str, RegistrationSummary], dict[str, list[PairRow]]]:
        """Summaries and pair rows of the further poses seen in this epoch of ``stage``, by key; their
        metrics are reset."""
        summaries: dict[str, RegistrationSummary] = {}
        rows: dict[str, list[PairRow]] = {}
        for key, metric in sorted(self._extra_metrics.get(stage, {}).items()):
            if metric.update_count == 0:
                continue
            summaries[key] = metric.compute()
            rows[key] = metric.pair_rows()
            metric.reset()
        return summaries, rows

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._update("val", pl_module, outputs)

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._update("test", pl_module, outputs)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._finish("val", trainer, pl_module)

    def on_test_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        summary = self._finish("test", trainer, pl_module)
        if summary is None or self.write_dir is None or not trainer.is_global_zero:
            return
        source = summary["pose_source"] or "unknown"
        skips = getattr(getattr(trainer, "datamodule", None), "skips", None)
        extras = self.extra_summaries.get("test") or None  # None: no extra_poses key, the file as before
        # pairs first: a metrics.json that names pairs.jsonl is never there without it (both atomic)
        write_pairs_jsonl(self.write_dir / PAIRS_FILE, self.test_pairs)
        write_metrics_json(self.write_dir / "metrics.json", summary, split="test", pose_source=source,
                           data_skips=skips("test") if skips is not None else None, extra_poses=extras,
                           pairs=PAIRS_FILE, diagnostics=self.diagnostics.get("test"))
        write_metrics_markdown(self.write_dir / "metrics.md", summary, split="test", pose_source=source,
                               extra_poses=extras)


def _extra_logs(stage: str, extras: Mapping[str, RegistrationSummary]) -> dict[str, float]:
    """``{stage}/{RR,RRE_deg,RTE_m}_{key}`` of each further pose's overall values, the undefined left out."""
    return {
        f"{stage}/{name}_{key}": value
        for key, summary in extras.items()
        for name in EXTRA_POSE_METRICS
        if (value := summary["overall"][name]) is not None
    }


def _weights_step(trainer: L.Trainer, pl_module: L.LightningModule) -> int | None:
    """The training steps behind the tested weights: a loaded checkpoint's (an evaluation's trainer starts at
    step 0), else the trainer's."""
    trained = getattr(pl_module, "trained_steps", None)
    return int(trained) if trained is not None else getattr(trainer, "global_step", None)


def _run_seed(pl_module: L.LightningModule) -> int | None:
    """The run's seed: ``pl_module.run_config["seed"]`` (the resolved config a built or loaded model carries;
    for a checkpoint, the seed it was trained with), None when the module has none."""
    config = getattr(pl_module, "run_config", None)
    seed = config.get("seed") if isinstance(config, Mapping) else None
    return None if seed is None else int(seed)


def pairs_file_rows(
    rows: list[PairRow],
    extra_rows: Mapping[str, list[PairRow]],
    seed: int | None,
    step: int | None,
) -> list[dict[str, Any]]:
    """The ``pairs.jsonl`` rows of a test epoch: each pair's protocol-pose row with the run's ``seed`` and
    ``step`` and, where there are further poses, ``extra_poses: {key: {RMSE, RRE_deg, RTE_m, registered}}``;
    sorted by ``(scene, pair_id)`` (stable), so the file does not depend on how processes shared the pairs.

    Args:
        rows: (N,) the main metric's rows, in update order (rank order under torch.distributed).
        extra_rows: ``{key: (N,) rows}`` of each further pose's metric, in the same order: every metric was
            updated with the same step outputs in the same order and gathered the same way, so the i-th rows
            are the same pair (checked; pair ids need not be unique, so they are matched by position).
        seed: the run's seed, None when unknown.
        step: the trainer's global step.

    Raises:
        ValueError: a further pose's rows do not line up with the main rows.
    """
    for key, others in extra_rows.items():
        if [r["pair_id"] for r in others] != [r["pair_id"] for r in rows]:
            raise ValueError(f"the pair rows of the further pose {key!r} do not match the protocol pose's")
    merged = []
    for index, row in enumerate(rows):
        line: dict[str, Any] = {"pair_id": row["pair_id"], "scene": row["scene"], "seed": seed, "step": step,
                                **{k: v for k, v in row.items() if k not in ("pair_id", "scene")}}
        if extra_rows:
            line["extra_poses"] = {
                key: {name: others[index][name] for name in EXTRA_POSE_PAIR_KEYS}
                for key, others in sorted(extra_rows.items())
            }
        merged.append(line)
    return sorted(merged, key=lambda line: (line["scene"], line["pair_id"]))
