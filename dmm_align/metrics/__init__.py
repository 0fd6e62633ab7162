"""The 2D3D-MATR evaluation protocol: per-pair metrics, epoch summary, Lightning callback, reports."""

from dmm_align.metrics.callback import RegistrationMetricsCallback
from dmm_align.metrics.registration import (
    THRESHOLD_PRESETS,
    PairMetrics,
    Thresholds,
    correspondence_residuals,
    evaluate_pair,
    evaluate_step,
    get_thresholds,
    inlier_ratio,
    patch_inlier_ratio,
    preset_name,
    registration_rmse,
)
from dmm_align.metrics.report import (
    markdown_table,
    read_metrics_json,
    rich_table,
    summary_to_dict,
    write_metrics_json,
    write_metrics_markdown,
)
from dmm_align.metrics.torchmetrics_ import METRIC_NAMES, RegistrationMetrics, RegistrationSummary, scene_id

__all__ = [
    "METRIC_NAMES",
    "THRESHOLD_PRESETS",
    "PairMetrics",
    "RegistrationMetrics",
    "RegistrationMetricsCallback",
    "RegistrationSummary",
    "Thresholds",
    "correspondence_residuals",
    "evaluate_pair",
    "evaluate_step",
    "get_thresholds",
    "inlier_ratio",
    "markdown_table",
    "patch_inlier_ratio",
    "preset_name",
    "read_metrics_json",
    "registration_rmse",
    "rich_table",
    "scene_id",
    "summary_to_dict",
    "write_metrics_json",
    "write_metrics_markdown",
]
