"""The 2D3D-MATR evaluation protocol: per-pair metrics, epoch summary, Lightning callback, reports
(``metrics.json``, ``metrics.md``, ``pairs.jsonl``)."""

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
    METRICS_SCHEMA,
    PAIRS_FILE,
    markdown_table,
    read_metrics_json,
    read_pairs_jsonl,
    rich_table,
    summary_to_dict,
    write_metrics_json,
    write_metrics_markdown,
    write_pairs_jsonl,
)
from dmm_align.metrics.torchmetrics_ import (
    METRIC_NAMES,
    PairRow,
    RegistrationMetrics,
    RegistrationSummary,
    pair_row,
    scene_id,
)

__all__ = [
    "METRICS_SCHEMA",
    "METRIC_NAMES",
    "PAIRS_FILE",
    "THRESHOLD_PRESETS",
    "PairMetrics",
    "PairRow",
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
    "pair_row",
    "patch_inlier_ratio",
    "preset_name",
    "read_metrics_json",
    "read_pairs_jsonl",
    "registration_rmse",
    "rich_table",
    "scene_id",
    "summary_to_dict",
    "write_metrics_json",
    "write_metrics_markdown",
    "write_pairs_jsonl",
]
