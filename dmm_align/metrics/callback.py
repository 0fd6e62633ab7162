"""Lightning callback that evaluates the registration protocol on validation and test steps."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L

from dmm_align.metrics.registration import THRESHOLD_PRESETS, get_thresholds
from dmm_align.metrics.report import write_metrics_json, write_metrics_markdown
from dmm_align.metrics.torchmetrics_ import RegistrationMetrics, RegistrationSummary
from dmm_align.types import StepOutput

__all__ = ["RegistrationMetricsCallback"]


class RegistrationMetricsCallback(L.Callback):
    """Accumulates :class:`RegistrationMetrics` per stage from the :class:`StepOutput` that the module's
    ``validation_step`` / ``test_step`` return, and logs ``{stage}/{IR,FMR,RR,PIR,RRE_deg,RTE_m}`` at epoch
    end (PIR, RRE and RTE only when defined). The last summary of each stage is kept in :attr:`summaries`
    (``"val"``, ``"test"``; the sanity-check run goes to ``"sanity_check"``). After the test epoch,
    ``metrics.json`` and ``metrics.md`` are written into ``write_dir`` (rank 0) when it is set.

    Args:
        thresholds: a threshold preset name (``"matr"``, ``"diff2i2p"``) or ``{inlier_m, fmr_ratio, rmse_m}``
            (the config passes the ``protocol`` node's).
        mask_invalid_depth: leave correspondences without valid query depth out of IR (default: outliers).
        write_dir: folder for the test-stage ``metrics.json`` / ``metrics.md``; nothing is written when None.
        max_depth: query depths above this (metres) are invalid.
        pose_key: evaluate ``StepOutput.extra_poses[pose_key]`` instead of ``StepOutput.pose``.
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
        self._metrics: dict[str, RegistrationMetrics] = {}

    def summary_for(self, stage: str) -> RegistrationSummary:
        """The last summary of ``stage`` ("val", "test" or "sanity_check")."""
        if stage not in self.summaries:
            have = ", ".join(sorted(self.summaries)) or "none"
            raise KeyError(f"no registration summary for stage {stage!r}; have: {have}")
        return self.summaries[stage]

    def _metric(self, stage: str, pl_module: L.LightningModule) -> RegistrationMetrics:
        if stage not in self._metrics:
            self._metrics[stage] = RegistrationMetrics(
                self.thresholds, self.mask_invalid_depth, self.max_depth, self.pose_key
            )
        metric = self._metrics[stage]
        if metric.device != pl_module.device:
            metric.to(pl_module.device)
        return metric

    def _update(self, stage: str, pl_module: L.LightningModule, outputs: Any) -> None:
        if not isinstance(outputs, StepOutput):
            raise TypeError(
                f"RegistrationMetricsCallback needs the {stage} step to return a StepOutput; "
                f"got {type(outputs).__name__}"
            )
        self._metric(stage, pl_module).update(outputs)

    def _finish(
        self, stage: str, trainer: L.Trainer, pl_module: L.LightningModule
    ) -> RegistrationSummary | None:
        metric = self._metrics.get(stage)
        if metric is None or metric.update_count == 0:
            return None
        summary = metric.compute()
        metric.reset()
        self.summaries["sanity_check" if trainer.sanity_checking else stage] = summary
        logs = {f"{stage}/{name}": value for name, value in summary["overall"].items() if value is not None}
        if logs:
            pl_module.log_dict(logs, sync_dist=True)
        return summary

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
        write_metrics_json(self.write_dir / "metrics.json", summary, split="test", pose_source=source,
                           data_skips=skips("test") if skips is not None else None)
        write_metrics_markdown(self.write_dir / "metrics.md", summary, split="test", pose_source=source)
