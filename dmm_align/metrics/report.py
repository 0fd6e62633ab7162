"""Writes registration summaries: ``metrics.json`` (schema 2, or 1 without a pairs file), ``pairs.jsonl``,
a Markdown table and a rich table.

``metrics.json``::

    {"schema": 2, "split": "test", "pose_source": "ransac", "correspondences": "round 0, after the hinge",
     "thresholds": {"preset", "inlier_m", "fmr_ratio", "rmse_m", "max_depth_m", "mask_invalid_depth"},
     "overall": {"IR", "FMR", "RR", "PIR", "RRE_deg", "RTE_m"},
     "per_scene": {scene: {"IR", "FMR", "RR", "PIR", "RRE_deg", "RTE_m", "num_pairs"}},
     "num_pairs": N, "num_failed": F,
     "data": {"skipped_frames", "dropped_fragments", "skipped", "dropped"},
     "pairs": "pairs.jsonl",
     "extra_poses": {key: {"pose_source": "dpnp",
                           "overall": {"RR", "RRE_deg", "RTE_m"},
                           "per_scene": {scene: {"RR", "RRE_deg", "RTE_m"}}}},
     "diagnostics": {name: mean over the evaluated pairs}}

``data`` says what ``prepare`` skipped in the evaluated split's index (``on_bad_frame=skip``): the bad
frames and the fragments they dropped, so a number computed on fewer pairs says so.

``extra_poses`` (optional, additive to schemas 1 and 2) holds the further poses the model produced beside the
protocol pose (``StepOutput.extra_poses``, e.g. the hinge's differentiable PnP under ``"dpnp"``), each
evaluated on the same pairs and correspondences. Only the pose-dependent metrics are kept (IR, FMR and PIR
are those of ``overall``); ``per_scene`` has the same scenes as the top level. The key is absent when the
model produced no further pose, so such a file is the same as one written before the key existed.

``diagnostics`` (optional, additive) holds the mean over the evaluated pairs of each diagnostic scalar the
steps returned (``StepOutput.diagnostics``, e.g. the fine stage's ``fine_top1`` and its chance
``fine_top1_chance``), each over the pairs where it is defined (null where it is defined on none). It is
absent when the steps returned none.

``pairs`` (schema 2) names the per-pair file beside it, relative to the folder of ``metrics.json``. A
document written without one (``metrics_val.json``: only the test epoch writes pairs) has no ``pairs`` key
and is schema 1, byte for byte the file written before pairs existed; :func:`read_metrics_json` reads both.

``pairs.jsonl`` (:func:`write_pairs_jsonl`): one JSON object per line and evaluated pair, sorted by
``(scene, pair_id)`` (the same file whatever the number of processes)::

    {"pair_id", "scene", "seed", "step", "IR", "PIR", "correspondences", "patch_pairs", "RMSE", "RRE_deg",
     "RTE_m", "registered", "pose_source",
     "extra_poses": {key: {"RMSE", "RRE_deg", "RTE_m", "registered"}}}

``seed`` is the run's seed (null when unknown), ``step`` the trainer's global step of the evaluated weights;
``PIR`` and ``patch_pairs`` are null for matchers without patches; ``extra_poses`` is absent when the model
produced no further pose. The overall numbers of ``metrics.json`` follow from these lines: e.g. RR is the
mean over scenes of each scene's mean of ``registered``.

Fractions are in [0, 1]; undefined values (PIR without patches, RRE/RTE without a registered pair) are null.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from dmm_align.metrics.torchmetrics_ import METRIC_NAMES

__all__ = [
    "EXTRA_POSE_METRICS",
    "METRICS_SCHEMA",
    "METRICS_SCHEMAS",
    "PAIRS_FILE",
    "PAIR_KEYS",
    "EXTRA_POSE_PAIR_KEYS",
    "extra_poses_to_dict",
    "summary_to_dict",
    "write_metrics_json",
    "read_metrics_json",
    "write_metrics_markdown",
    "write_pairs_jsonl",
    "read_pairs_jsonl",
    "iter_pairs_jsonl",
    "markdown_table",
    "extra_poses_table",
    "rich_table",
]

METRICS_SCHEMA = 2
"""The schema of a ``metrics.json`` with a pairs file (``pairs``); one without is schema 1."""
METRICS_SCHEMAS: tuple[int, ...] = (1, 2)
"""The schemas :func:`read_metrics_json` reads: 2 is 1 plus the required ``pairs`` key."""
PAIRS_FILE = "pairs.jsonl"
"""The per-pair file the test epoch writes beside ``metrics.json``."""
PAIR_KEYS: tuple[str, ...] = (
    "pair_id", "scene", "seed", "step", "IR", "PIR", "correspondences", "patch_pairs", "RMSE", "RRE_deg",
    "RTE_m", "registered", "pose_source",
)
"""The keys of every ``pairs.jsonl`` line (``extra_poses`` follows where the model produced further poses)."""
EXTRA_POSE_PAIR_KEYS: tuple[str, ...] = ("RMSE", "RRE_deg", "RTE_m", "registered")
"""What a ``pairs.jsonl`` line keeps of each further pose: the pose-dependent values."""
_TOP_KEYS = (
    "schema", "split", "pose_source", "correspondences", "thresholds", "overall", "per_scene", "num_pairs",
    "num_failed", "data", "pairs", "extra_poses", "diagnostics",
)
# absent from files written before they were recorded; extra_poses also from runs without further poses;
# pairs from schema 1 (and so from every metrics_val.json)
_OPTIONAL_KEYS = {"correspondences", "data", "pairs", "extra_poses", "diagnostics"}
_PERCENT = ("IR", "FMR", "RR", "PIR")
EXTRA_POSE_METRICS: tuple[str, ...] = ("RR", "RRE_deg", "RTE_m")
"""The metrics ``extra_poses`` reports per pose: those that depend on the pose (IR, FMR, PIR do not)."""
_EXTRA_POSE_KEYS = ("pose_source", "overall", "per_scene")


def _clean(value: Any) -> Any:
    """JSON-safe values: non-finite floats -> None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    return value


def _pose_metrics(values: Mapping[str, Any]) -> dict[str, Any]:
    """The pose-dependent metrics (:data:`EXTRA_POSE_METRICS`) of an ``overall`` or ``per_scene`` entry."""
    return {key: values.get(key) for key in EXTRA_POSE_METRICS}


def extra_poses_to_dict(extra_poses: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The ``extra_poses`` section of ``metrics.json``: per pose key, its solver and its RR / RRE / RTE.

    Args:
        extra_poses: ``{key: summary}``, each a :class:`RegistrationSummary` of that pose or an
            ``extra_poses`` entry of a document (so a read document re-renders unchanged).

    Returns:
        ``{key: {"pose_source", "overall": {RR, RRE_deg, RTE_m}, "per_scene": {scene: {...}}}}``, keys sorted.
    """
    return {str(key): _extra_pose_entry(extra_poses[key]) for key in sorted(extra_poses)}


def _extra_pose_entry(summary: Mapping[str, Any]) -> dict[str, Any]:
    """One ``extra_poses`` entry: the pose's solver, its overall and per-scene RR / RRE / RTE."""
    return {
        "pose_source": summary.get("pose_source") or "unknown",  # as the protocol pose's, never null
        "overall": _pose_metrics(summary["overall"]),
        "per_scene": {scene: _pose_metrics(values) for scene, values in summary["per_scene"].items()},
    }


def summary_to_dict(
    summary: Mapping[str, Any],
    split: str | None = None,
    pose_source: str | None = None,
    data_skips: Mapping[str, list[str]] | None = None,
    extra_poses: Mapping[str, Mapping[str, Any]] | None = None,
    pairs: str | None = None,
    diagnostics: Mapping[str, float | None] | None = None,
) -> dict[str, Any]:
    """The ``metrics.json`` document of a summary (a :class:`RegistrationSummary` or such a document);
    ``data_skips`` (``{"skipped", "dropped"}`` messages, :meth:`PairDataModule.skips`) fills ``data``;
    ``extra_poses`` (``{key: summary}`` of the further poses, :func:`extra_poses_to_dict`) fills
    ``extra_poses``, which is left out when there is none (the document's own when None); ``pairs`` (the
    per-pair file, relative to the document's folder; the document's own when None) makes it schema 2;
    ``diagnostics`` (``{name: mean}``; the document's own when None) fills ``diagnostics``, left out when empty."""
    source = dict(summary)
    overall = {key: source["overall"].get(key) for key in METRIC_NAMES}
    per_scene = {
        scene: {**{key: values.get(key) for key in METRIC_NAMES}, "num_pairs": int(values["num_pairs"])}
        for scene, values in source["per_scene"].items()
    }
    pairs = pairs if pairs is not None else source.get("pairs")
    document = {
        # schema 1 without a pairs file: such a document is the same as one written before pairs existed
        "schema": METRICS_SCHEMA if pairs else 1,
        "split": split if split is not None else source.get("split"),
        "pose_source": pose_source if pose_source is not None else source.get("pose_source"),
        "correspondences": source.get("correspondences"),
        "thresholds": dict(source.get("thresholds", {})),
        "overall": overall,
        "per_scene": per_scene,
        "num_pairs": int(source["num_pairs"]),
        "num_failed": int(source["num_failed"]),
        "data": _data_document(data_skips if data_skips is not None else source.get("data")),
    }
    if pairs:
        document["pairs"] = str(pairs)
    extras = extra_poses if extra_poses is not None else source.get("extra_poses")
    if extras:  # absent rather than empty: a run without further poses writes the same file as before
        document["extra_poses"] = extra_poses_to_dict(extras)
    means = diagnostics if diagnostics is not None else source.get("diagnostics")
    if means:
        document["diagnostics"] = {str(name): None if value is None else float(value)
                                   for name, value in sorted(means.items())}
    return _clean(document)


def _data_document(skips: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """``data`` of metrics.json: counts and messages of what prepare skipped (None when unknown)."""
    if skips is None:
        return None
    skipped, dropped = list(skips.get("skipped", [])), list(skips.get("dropped", []))
    return {"skipped_frames": len(skipped), "dropped_fragments": len(dropped), "skipped": skipped, "dropped": dropped}


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise


def write_metrics_json(
    path: str | os.PathLike[str],
    summary: Mapping[str, Any],
    split: str,
    pose_source: str | None = None,
    data_skips: Mapping[str, list[str]] | None = None,
    extra_poses: Mapping[str, Mapping[str, Any]] | None = None,
    pairs: str | None = None,
    diagnostics: Mapping[str, float | None] | None = None,
) -> Path:
    """Writes ``metrics.json`` atomically (temporary file + ``os.replace``) and returns its path.

    Args:
        path: the file to write.
        summary: the epoch summary.
        split: dataset split evaluated ("test", "val", ...).
        pose_source: solver of the evaluated poses; the summary's own when None.
        data_skips: what prepare skipped in the evaluated split's index (``data`` in the file).
        extra_poses: ``{key: summary}`` of the further poses (``extra_poses`` in the file; none: no key).
        pairs: the per-pair file written beside it (:func:`write_pairs_jsonl`), relative to ``path``'s
            folder; the file is then schema 2 (none: schema 1, no ``pairs`` key).
        diagnostics: ``{name: mean over the pairs}`` of the steps' diagnostics (none or empty: no key).
    """
    path = Path(path)
    document = summary_to_dict(summary, split, pose_source, data_skips, extra_poses, pairs, diagnostics)
    _atomic_write(path, json.dumps(document, indent=2, allow_nan=False) + "\n")
    return path


def read_metrics_json(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Reads a ``metrics.json`` of schema 1 or 2 and checks it (raises ValueError on a mismatch): schema 2
    needs ``pairs`` (a file name), schema 1 has none; ``extra_poses`` is optional, and checked where present."""
    document = json.loads(Path(path).read_text(encoding="utf-8"))
    required = set(_TOP_KEYS) - _OPTIONAL_KEYS
    schema = document.get("schema")
    if schema not in METRICS_SCHEMAS or not required <= set(document) <= set(_TOP_KEYS):
        schemas = " or ".join(f"schema-{s}" for s in METRICS_SCHEMAS)
        raise ValueError(f"{path}: not a {schemas} metrics.json (schema {schema!r}, keys {list(document)})")
    pairs = document.get("pairs")
    if schema == 2 and not (isinstance(pairs, str) and pairs):
        raise ValueError(f"{path}: a schema-2 metrics.json names its pairs file under 'pairs' (got {pairs!r})")
    if schema == 1 and "pairs" in document:
        raise ValueError(f"{path}: a schema-1 metrics.json has no 'pairs' key (schema 2 has)")
    _check_extra_poses(path, document.get("extra_poses"))
    _check_diagnostics(path, document.get("diagnostics"))
    return document


def _pair_line(row: Mapping[str, Any]) -> str:
    """One ``pairs.jsonl`` line: the row's :data:`PAIR_KEYS` in order, then ``extra_poses`` when present;
    non-finite floats as null (JSON has no inf / NaN)."""
    line = {key: row.get(key) for key in PAIR_KEYS}
    extras = row.get("extra_poses")
    if extras:
        line["extra_poses"] = {
            str(key): {name: extras[key].get(name) for name in EXTRA_POSE_PAIR_KEYS} for key in sorted(extras)
        }
    return json.dumps(_clean(line), allow_nan=False, separators=(", ", ": "))


def write_pairs_jsonl(path: str | os.PathLike[str], rows: list[Mapping[str, Any]]) -> Path:
    """Writes ``pairs.jsonl`` atomically (temporary file + ``os.replace``) and returns its path.

    Args:
        path: the file to write.
        rows: one mapping per evaluated pair with :data:`PAIR_KEYS` (a missing key is written as null) and
            optionally ``extra_poses: {key: {RMSE, RRE_deg, RTE_m, registered}}``; written in the given order.
    """
    path = Path(path)
    _atomic_write(path, "".join(_pair_line(row) + "\n" for row in rows))
    return path


def read_pairs_jsonl(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Reads a ``pairs.jsonl``: one dict per line, in file order (blank lines are skipped).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line that is not a JSON object with every key of :data:`PAIR_KEYS`, or whose
            ``extra_poses`` is not ``{key: {RMSE, RRE_deg, RTE_m, registered}}``; the message names the file
            and the line number (1-based).
    """
    return [row for _, row in iter_pairs_jsonl(path)]


def iter_pairs_jsonl(path: str | os.PathLike[str]) -> Iterator[tuple[int, dict[str, Any]]]:
    """``(line number, row)`` of each line of a ``pairs.jsonl`` (1-based, blank lines skipped), checked as
    :func:`read_pairs_jsonl` does; the line numbers let a reader name the line of a value it rejects."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pairs file")
    with path.open(encoding="utf-8") as handle:
        for number, text in enumerate(handle, start=1):
            if text.strip():
                yield number, _parse_pair_line(path, number, text)


def _parse_pair_line(path: Path, number: int, text: str) -> dict[str, Any]:
    """One checked ``pairs.jsonl`` line (see :func:`read_pairs_jsonl`)."""
    where = f"{path}:{number}"
    try:
        row = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: not JSON ({error.msg})") from None
    if not isinstance(row, dict):
        raise ValueError(f"{where}: a pairs.jsonl line is a JSON object, got {type(row).__name__}")
    missing = [key for key in PAIR_KEYS if key not in row]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    if not isinstance(row["pair_id"], str) or not row["pair_id"]:
        raise ValueError(f"{where}: pair_id must be a non-empty string, got {row['pair_id']!r}")
    if not isinstance(row["registered"], bool):
        raise ValueError(f"{where}: registered must be true or false, got {row['registered']!r}")
    extras = row.get("extra_poses", {})
    entries_ok = isinstance(extras, dict) and all(
        isinstance(entry, dict) and set(EXTRA_POSE_PAIR_KEYS) <= set(entry) for entry in extras.values()
    )
    if not entries_ok:
        keys = ", ".join(EXTRA_POSE_PAIR_KEYS)
        raise ValueError(f"{where}: extra_poses must map each pose key to {{{keys}}}")
    return row


def _check_extra_poses(path: str | os.PathLike[str], extras: Any) -> None:
    """Raises ValueError unless ``extras`` is None or ``{key: {"pose_source", "overall", "per_scene"}}``."""
    if extras is None:
        return
    entries_ok = isinstance(extras, dict) and all(
        isinstance(entry, dict) and set(entry) == set(_EXTRA_POSE_KEYS) for entry in extras.values()
    )
    if not entries_ok:
        raise ValueError(f"{path}: extra_poses must map each pose key to {{{', '.join(_EXTRA_POSE_KEYS)}}}")


def _check_diagnostics(path: str | os.PathLike[str], diagnostics: Any) -> None:
    """Raises ValueError unless ``diagnostics`` is None or ``{name: number or null}``."""
    if diagnostics is None:
        return
    valid = isinstance(diagnostics, dict) and all(
        value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))
        for value in diagnostics.values()
    )
    if not valid:
        raise ValueError(f"{path}: diagnostics must map each name to a number or null")


def _format(key: str, value: Any) -> str:
    if value is None:
        return "-"
    if key in _PERCENT:
        return f"{100.0 * value:.1f}"
    if key == "RRE_deg":
        return f"{value:.2f}"
    if key == "RTE_m":
        return f"{value:.3f}"
    return str(value)


_HEADERS = ("Scene", "IR (%)", "FMR (%)", "RR (%)", "PIR (%)", "RRE (deg)", "RTE (m)", "Pairs")


def _rows(summary: Mapping[str, Any]) -> list[list[str]]:
    document = summary_to_dict(summary)
    rows = [
        [scene, *(_format(key, values[key]) for key in METRIC_NAMES), str(values["num_pairs"])]
        for scene, values in document["per_scene"].items()
    ]
    overall = document["overall"]
    rows.append(["Mean", *(_format(key, overall[key]) for key in METRIC_NAMES), str(document["num_pairs"])])
    return rows


def markdown_table(summary: Mapping[str, Any]) -> str:
    """A Markdown table: one row per scene and a ``Mean`` row (unweighted over scenes); IR/FMR/RR/PIR in
    percent with one decimal, RRE in degrees, RTE in metres, ``-`` where undefined."""
    rule = "|" + "|".join(["---"] + ["---:"] * (len(_HEADERS) - 1)) + "|"
    lines = ["| " + " | ".join(_HEADERS) + " |", rule]
    lines += ["| " + " | ".join(row) + " |" for row in _rows(summary)]
    return "\n".join(lines) + "\n"


def _caption(document: Mapping[str, Any]) -> str:
    thresholds = document.get("thresholds", {})
    parts = [f"split: {document.get('split')}", f"pose: {document.get('pose_source')}"]
    if thresholds:
        masked = thresholds.get("mask_invalid_depth")
        invalid = "invalid depth masked" if masked else "invalid depth = outlier"
        parts.append(
            f"thresholds: {thresholds.get('preset') or 'custom'} "
            f"(IR < {100 * thresholds['inlier_m']:.1f} cm, FMR: IR >= {100 * thresholds['fmr_ratio']:.0f} %, "
            f"RR: RMSE < {100 * thresholds['rmse_m']:.1f} cm, {invalid})"
        )
    parts.append(f"{document['num_pairs']} pairs, {document['num_failed']} pose failures")
    return "; ".join(parts)


_EXTRA_HEADERS = ("Pose", "Source", "RR (%)", "RRE (deg)", "RTE (m)")


def extra_poses_table(document: Mapping[str, Any]) -> str:
    """A Markdown table of the overall RR / RRE / RTE of the protocol pose (first row) and of each further
    pose of a ``metrics.json`` document; empty when it has no ``extra_poses``."""
    extras = document.get("extra_poses") or {}
    if not extras:
        return ""
    named = [("protocol", document.get("pose_source"), document["overall"])]
    named += [(key, entry["pose_source"], entry["overall"]) for key, entry in extras.items()]
    rows = [
        [key, str(source), *(_format(name, overall[name]) for name in EXTRA_POSE_METRICS)]
        for key, source, overall in named
    ]
    rule = "|" + "|".join(["---", "---"] + ["---:"] * len(EXTRA_POSE_METRICS)) + "|"
    lines = ["| " + " | ".join(_EXTRA_HEADERS) + " |", rule, *("| " + " | ".join(row) + " |" for row in rows)]
    return "\n".join(lines) + "\n"


def write_metrics_markdown(
    path: str | os.PathLike[str],
    summary: Mapping[str, Any],
    split: str,
    pose_source: str | None = None,
    extra_poses: Mapping[str, Mapping[str, Any]] | None = None,
) -> Path:
    """Writes ``metrics.md`` (a caption with the protocol, then :func:`markdown_table`) atomically; with
    ``extra_poses`` (``{key: summary}``) a section with :func:`extra_poses_table` follows."""
    path = Path(path)
    document = summary_to_dict(summary, split, pose_source, extra_poses=extra_poses)
    text = f"# Registration metrics\n\n{_caption(document)}\n\n{markdown_table(document)}"
    if "extra_poses" in document:  # without further poses the file is unchanged
        text += (
            "\n## Further poses\n\nOverall (mean over scenes) on the same pairs and correspondences; "
            f"IR, FMR and PIR do not depend on the pose.\n\n{extra_poses_table(document)}"
        )
    _atomic_write(path, text)
    return path


def rich_table(
    summary: Mapping[str, Any], title: str | None = "Registration metrics"
) -> Any:
    """The same table as :func:`markdown_table` as a ``rich.table.Table`` for terminal printing."""
    from rich.table import Table

    table = Table(title=title)
    for index, header in enumerate(_HEADERS):
        table.add_column(header, justify="left" if index == 0 else "right", no_wrap=index == 0)
    rows = _rows(summary)
    for row in rows[:-1]:
        table.add_row(*row)
    table.add_section()
    table.add_row(*rows[-1], style="bold")
    return table
