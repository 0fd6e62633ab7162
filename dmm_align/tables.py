"""The paper's Tables 1-6 regenerated from a sweep's run folders (``dmm-align tables``).

A **table spec** (``ablations/tables/table<N>.yaml``, :func:`load_table_spec`) names the table's rows, the
ablation preset of each (``ablations/ablation/<row>.yaml``; null for a quoted row of another published
method), the datasets, the metric columns and the paper's numbers::

    table: 4                      # the paper's table number
    label: "tab:matrix_main"      # its LaTeX label
    title: "..."                  # short title; caption: the paper's caption
    row_header: "Matching formulation"
    datasets: [7scenes]           # data.name of the paper's runs
    scenes: [{key: chess, label: Chess}, ...]   # or null (the scenes are those of the runs)
    layout: metrics               # metrics: a column per metric (mean over scenes);
                                  # scenes: a block per metric, a column per scene and the mean (Table 1)
    metrics: [IR, FMR, RR]        # of PIR, IR, FMR, RR
    rows:
      - name: "Strict doubly stochastic"
        ablation: t4_strict_ds    # the row's preset (its runs carry it as model.name)
        paper: {IR: 52.6, FMR: 92.0, RR: 82.4}   # percent; per scene: {IR: {chess: 34.2, ..., mean: 22.8}}
        quoted: false             # true: another method's published numbers, no runs (ablation null)
        built: true               # false: the row's components do not exist yet (shown as "not built")
        latex: null               # the row's name in LaTeX output, when it differs

**Runs** (:func:`find_runs`): every folder under the sweep folder with a ``metrics.json``, an ``error.txt``
or a run ``config.yaml`` (hidden folders, ``wandb``/``checkpoints`` and the stale runs ``dmm-align sweep``
moved aside, ``<run>.stale-<time>``, are skipped). The run's
``config.yaml`` (the resolved config the tasks write) gives its row (``model.name``), seed (``seed``) and
dataset (``data.name``); ``metrics.json`` (:func:`dmm_align.metrics.report.read_metrics_json`) its numbers,
and, in schema 2, its ``pairs.jsonl``. A folder without ``metrics.json`` is a failed or unfinished run:
its row is shown as missing with the last line of its ``error.txt``.

**Cells** (percent): the mean +- sample std over a row's runs (its seeds) of ``metrics.json``'s number
(``overall`` for the mean column, ``per_scene`` for a scene), a 95 % percentile bootstrap interval over
pairs (:func:`bootstrap_interval`; only when every run of the row has a ``pairs.jsonl``), and the paper's
number. Per pair (as ``benchmarks/compare.py``): RR = ``registered``, IR = ``IR``, FMR = ``IR >=`` the run's
``thresholds.fmr_ratio``, PIR = ``PIR`` (null left out); a run's statistic is the unweighted mean over scenes
of each scene's mean, as ``metrics.json``'s ``overall``; the row's is the mean over its runs. The best mean
per column among the rows with runs (at the shown precision; ties all) is bold.

A table is rendered once per dataset its rows have runs on (the spec's first dataset when none has any):
a table of runs on another dataset (e.g. the ``redkitchen`` sample) shows that dataset's scenes, with the
paper's numbers (of the paper's dataset) beside, matched by scene key where the paper has per-scene numbers.
"""

from __future__ import annotations

import csv
import io
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from dmm_align.metrics.report import read_metrics_json, read_pairs_jsonl
from dmm_align.paths import ABLATIONS_DIR

__all__ = [
    "TABLES_DIR", "PRESETS_DIR", "TABLE_METRICS", "LAYOUTS", "FORMATS", "MEAN",
    "TablesError", "Scene", "TableRow", "TableSpec", "Run", "Cell", "RowResult", "Block", "RenderedTable",
    "ablation_presets", "available_tables", "load_table_spec", "load_table_specs", "parse_table_number",
    "find_runs", "pair_values", "bootstrap_interval", "build_tables", "render_markdown", "render_latex",
    "render_csv", "render_tables",
]

TABLES_DIR = ABLATIONS_DIR / "tables"
"""The table specs: ``table<N>.yaml``."""
PRESETS_DIR = ABLATIONS_DIR / "ablation"
"""The ablation presets (the ``ablation`` config group): ``<row>.yaml``."""
TABLE_METRICS: tuple[str, ...] = ("PIR", "IR", "FMR", "RR")
"""The metrics a table can show (all fractions in the runs, percent in the tables; higher is better)."""
METRIC_TITLES = {"PIR": "Patch Inlier Ratio", "IR": "Inlier Ratio", "FMR": "Feature Matching Recall",
                 "RR": "Registration Recall"}
LAYOUTS: tuple[str, ...] = ("metrics", "scenes")
FORMATS: tuple[str, ...] = ("md", "latex", "csv")
MEAN = "mean"
"""The key of the mean over scenes (a paper number's ``mean``, the mean column)."""
DEFAULT_RESAMPLES = 1000
_SKIP_DIRS = {"wandb", "checkpoints", "__pycache__"}
_STALE_MARK = ".stale-"  # dmm_align.sweep.STALE_MARK
_ROW_KEYS = {"name", "ablation", "paper", "quoted", "built", "latex"}
_SPEC_KEYS = {"table", "label", "title", "caption", "row_header", "datasets", "scenes", "layout", "metrics", "rows"}
_REQUIRED_SPEC_KEYS = {"table", "label", "title", "datasets", "layout", "metrics", "rows"}
_CHUNK = 250  # bootstrap replicates drawn at once


class TablesError(ValueError):
    """A bad table spec, an unknown table, or a missing sweep folder (the message says which)."""


# ----------------------------------------------------------------------------------------------------------
# table specs


@dataclass(frozen=True)
class Scene:
    """A scene column: ``key`` as in the runs' ``per_scene`` (a ``7scenes-`` prefix dropped), its label."""

    key: str
    label: str


@dataclass(frozen=True)
class TableRow:
    """One row of a table spec (see the module docstring)."""

    name: str
    ablation: str | None
    paper: Mapping[str, Any]
    quoted: bool = False
    built: bool = True
    latex: str | None = None

    def paper_value(self, metric: str, scene: str = MEAN) -> float | None:
        """The paper's number (percent) of ``metric`` in ``scene`` (``MEAN``: the mean); None when the paper
        has none (a mean-only number has no per-scene values)."""
        value = self.paper.get(metric)
        if isinstance(value, Mapping):
            value = value.get(scene)
        elif scene != MEAN:
            value = None
        return None if value is None else float(value)


@dataclass(frozen=True)
class TableSpec:
    """A parsed ``ablations/tables/table<N>.yaml`` (see the module docstring)."""

    number: int
    label: str
    title: str
    caption: str
    row_header: str
    datasets: tuple[str, ...]
    scenes: tuple[Scene, ...]
    layout: str
    metrics: tuple[str, ...]
    rows: tuple[TableRow, ...]
    path: Path | None = None

    @property
    def ablations(self) -> list[str]:
        """The presets of the table's rows, in row order."""
        return [row.ablation for row in self.rows if row.ablation is not None]


def ablation_presets(directory: str | os.PathLike[str] | None = None) -> list[str]:
    """The ablation presets (``ablations/ablation/<row>.yaml``), sorted."""
    directory = Path(directory) if directory is not None else PRESETS_DIR
    return sorted(path.stem for path in directory.glob("*.yaml"))


def available_tables(directory: str | os.PathLike[str] | None = None) -> list[int]:
    """The numbers of the table specs (``table<N>.yaml``), sorted."""
    directory = Path(directory) if directory is not None else TABLES_DIR
    numbers = []
    for path in directory.glob("table*.yaml"):
        suffix = path.stem[len("table"):]
        if suffix.isdigit():
            numbers.append(int(suffix))
    return sorted(numbers)


def parse_table_number(text: str | int, directory: str | os.PathLike[str] | None = None) -> int:
    """``4``, ``"4"``, ``"table4"`` or ``"Table 4"`` -> 4; raises TablesError for an unknown table."""
    known = available_tables(directory)
    raw = str(text).strip().lower().replace(" ", "")
    raw = raw[len("table"):] if raw.startswith("table") else raw
    if not raw.isdigit() or int(raw) not in known:
        raise TablesError(f"unknown table {text!r}; tables: {', '.join(map(str, known)) or 'none'} "
                          f"(specs in {Path(directory) if directory else TABLES_DIR}/table<N>.yaml)")
    return int(raw)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_paper(where: str, paper: Any, metrics: Sequence[str], scene_keys: set[str]) -> dict[str, Any]:
    if not isinstance(paper, Mapping):
        raise TablesError(f"{where}: paper must map metric -> number (or scene -> number), got {paper!r}")
    for metric, value in paper.items():
        if metric not in metrics:
            raise TablesError(f"{where}: paper metric {metric!r} is not a column of the table ({', '.join(metrics)})")
        values = value.items() if isinstance(value, Mapping) else [(MEAN, value)]
        for scene, number in values:
            if scene != MEAN and scene not in scene_keys:
                raise TablesError(f"{where}: paper {metric}.{scene}: not a scene of the table "
                                  f"({', '.join(sorted(scene_keys)) or 'none'}) nor {MEAN!r}")
            if not _is_number(number) or not 0.0 <= float(number) <= 100.0:
                name = f"{metric}.{scene}" if isinstance(value, Mapping) else metric
                raise TablesError(f"{where}: paper {name} must be a percentage (a number in [0, 100]), got {number!r}")
    return dict(paper)


def load_table_spec(
    table: int | str | os.PathLike[str],
    directory: str | os.PathLike[str] | None = None,
    presets: Iterable[str] | None = None,
) -> TableSpec:
    """Reads and checks one table spec: a table number (``ablations/tables/table<N>.yaml``) or a path.

    Args:
        table: the table's number (or ``"table4"``), or the path of a spec file.
        directory: where the specs live (default :data:`TABLES_DIR`).
        presets: the known ablation presets (default :func:`ablation_presets`); a row naming another is an
            error.

    Raises:
        TablesError: an unknown table, or a spec that is not as the module docstring says (the message
            names the file and the key).
    """
    if isinstance(table, os.PathLike) or (isinstance(table, str) and table.endswith((".yaml", ".yml"))):
        path = Path(table)
    else:
        number = parse_table_number(table, directory)
        path = (Path(directory) if directory is not None else TABLES_DIR) / f"table{number}.yaml"
    if not path.is_file():
        raise TablesError(f"{path}: no such table spec")
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as error:
        raise TablesError(f"{path}: not YAML ({error})") from None
    if not isinstance(document, Mapping):
        raise TablesError(f"{path}: a table spec is a mapping, got {type(document).__name__}")
    unknown, missing = set(document) - _SPEC_KEYS, _REQUIRED_SPEC_KEYS - set(document)
    if unknown or missing:
        raise TablesError(f"{path}: unknown keys {sorted(unknown)}, missing keys {sorted(missing)}")
    number = document["table"]
    if not isinstance(number, int) or isinstance(number, bool):
        raise TablesError(f"{path}: table must be the paper's table number, got {number!r}")
    layout = document["layout"]
    if layout not in LAYOUTS:
        raise TablesError(f"{path}: layout {layout!r}; layouts: {', '.join(LAYOUTS)}")
    metrics = document["metrics"]
    if not isinstance(metrics, list) or not metrics or any(m not in TABLE_METRICS for m in metrics):
        raise TablesError(f"{path}: metrics must be a non-empty list of {', '.join(TABLE_METRICS)}, got {metrics!r}")
    datasets = document["datasets"]
    if not isinstance(datasets, list) or not datasets or not all(isinstance(d, str) for d in datasets):
        raise TablesError(f"{path}: datasets must be a non-empty list of data.name values, got {datasets!r}")
    scenes = []
    for entry in document.get("scenes") or []:
        if not isinstance(entry, Mapping) or set(entry) != {"key", "label"}:
            raise TablesError(f"{path}: each scene is {{key, label}}, got {entry!r}")
        scenes.append(Scene(str(entry["key"]), str(entry["label"])))
    if layout == "scenes" and not scenes:
        raise TablesError(f"{path}: layout scenes needs the scene list (scenes)")
    known = set(ablation_presets() if presets is None else presets)
    rows_doc = document["rows"]
    if not isinstance(rows_doc, list) or not rows_doc:
        raise TablesError(f"{path}: rows must be a non-empty list")
    rows, names = [], set()
    for index, entry in enumerate(rows_doc):
        where = f"{path}: rows[{index}]"
        if not isinstance(entry, Mapping) or not {"name", "ablation", "paper"} <= set(entry) <= _ROW_KEYS:
            raise TablesError(f"{where}: a row has name, ablation, paper (and optionally quoted, built, latex); "
                              f"got {entry!r}")
        name, ablation = entry["name"], entry["ablation"]
        quoted, built = entry.get("quoted", False), entry.get("built", True)
        if not isinstance(name, str) or not name or name in names:
            raise TablesError(f"{where}: name must be a non-empty string, unique in the table; got {name!r}")
        names.add(name)
        if not isinstance(quoted, bool) or not isinstance(built, bool):
            raise TablesError(f"{where}: quoted and built are true or false")
        if quoted and ablation is not None:
            raise TablesError(f"{where} ({name}): a quoted row has no runs (ablation: null)")
        if not quoted and ablation is None:
            raise TablesError(f"{where} ({name}): a row of ours names its ablation preset (or is quoted: true)")
        if ablation is not None and ablation not in known:
            raise TablesError(f"{where} ({name}): ablation {ablation!r} is not a preset in {PRESETS_DIR} "
                              f"(presets: {', '.join(sorted(known))})")
        paper = _check_paper(f"{where} ({name})", entry["paper"], metrics, {s.key for s in scenes})
        rows.append(TableRow(name, ablation, paper, quoted, built, entry.get("latex")))
    return TableSpec(
        number=number, label=str(document["label"]), title=str(document["title"]),
        caption=str(document.get("caption") or document["title"]), row_header=str(document.get("row_header") or "Model"),
        datasets=tuple(datasets), scenes=tuple(scenes), layout=layout, metrics=tuple(metrics), rows=tuple(rows),
        path=path,
    )


def load_table_specs(directory: str | os.PathLike[str] | None = None) -> dict[int, TableSpec]:
    """Every table spec, by number."""
    return {number: load_table_spec(number, directory) for number in available_tables(directory)}


# ----------------------------------------------------------------------------------------------------------
# runs


@dataclass
class Run:
    """One run folder of a sweep.

    Attributes:
        folder: the folder.
        row: ``model.name`` of its ``config.yaml`` (None without one).
        dataset: ``data.name`` (None when unknown).
        seed: ``seed`` (None when unknown).
        metrics: its ``metrics.json`` document; None for a failed or unfinished run.
        pairs: its ``pairs.jsonl`` rows (schema 2); None without one.
        error: why the run has no metrics (the last line of ``error.txt``, or what is absent).
        notes: other problems (an unreadable pairs file, ...).
    """

    folder: Path
    row: str | None
    dataset: str | None
    seed: int | None
    metrics: dict[str, Any] | None = None
    pairs: list[dict[str, Any]] | None = None
    error: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.metrics is not None


def _last_line(text: str, limit: int = 300) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    line = lines[-1] if lines else "(empty)"
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _read_config(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as error:
        return None, f"config.yaml unreadable ({_last_line(str(error))})"
    return (document, None) if isinstance(document, dict) else (None, "config.yaml is not a mapping")


def _get(document: Mapping[str, Any] | None, *keys: str) -> Any:
    for key in keys:
        if not isinstance(document, Mapping):
            return None
        document = document.get(key)
    return document


def _load_run(folder: Path, files: set[str]) -> Run | None:
    config, config_error = _read_config(folder / "config.yaml") if "config.yaml" in files else (None, None)
    row, dataset, seed = _get(config, "model", "name"), _get(config, "data", "name"), _get(config, "seed")
    if "metrics.json" not in files and "error.txt" not in files and not isinstance(row, str):
        return None  # a config.yaml of something else (not a run folder)
    run = Run(folder, row if isinstance(row, str) else None, dataset if isinstance(dataset, str) else None,
              seed if isinstance(seed, int) and not isinstance(seed, bool) else None)
    if config_error:
        run.notes.append(config_error)
    elif config is None:
        run.notes.append("no config.yaml: its row, seed and dataset are unknown")
    if "metrics.json" in files:
        try:
            run.metrics = read_metrics_json(folder / "metrics.json")
        except (OSError, ValueError) as error:
            run.error = f"metrics.json unreadable: {_last_line(str(error))}"
    if run.metrics is None:
        if "error.txt" in files:
            try:
                run.error = f"error.txt: {_last_line((folder / 'error.txt').read_text(encoding='utf-8', errors='replace'))}"
            except OSError as error:
                run.error = f"error.txt unreadable ({error})"
        elif run.error is None:
            extra = " (only metrics_val.json)" if "metrics_val.json" in files else ""
            run.error = f"no metrics.json{extra}: the run did not finish"
        return run
    pairs_name = run.metrics.get("pairs")
    if pairs_name:
        try:
            run.pairs = read_pairs_jsonl(folder / pairs_name)
        except (OSError, ValueError) as error:
            run.notes.append(f"pairs unreadable, no interval: {_last_line(str(error))}")
    return run


def find_runs(sweep_dir: str | os.PathLike[str]) -> list[Run]:
    """Every run folder under ``sweep_dir`` (itself included), in path order (see the module docstring).

    Raises:
        TablesError: ``sweep_dir`` does not exist or is not a folder.
    """
    root = Path(sweep_dir)
    if not root.exists():
        raise TablesError(f"{root}: no such sweep folder")
    if not root.is_dir():
        raise TablesError(f"{root}: not a folder (give the folder that holds the sweep's run folders)")
    runs = []
    for folder, dirs, files in os.walk(root):
        # a ".stale-" folder is a run `dmm-align sweep` moved aside (its config or code changed): not a run
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in _SKIP_DIRS and _STALE_MARK not in d)
        names = set(files)
        if names & {"metrics.json", "error.txt", "config.yaml"}:
            run = _load_run(Path(folder), names)
            if run is not None:
                runs.append(run)
    return runs


def _scene_key(name: str) -> str:
    return name[len("7scenes-"):] if name.startswith("7scenes-") else name


# ----------------------------------------------------------------------------------------------------------
# statistics


def pair_values(run: Run, metric: str) -> dict[str, tuple[list[str], np.ndarray]]:
    """``{scene: (pair ids, values)}`` of one run's ``pairs.jsonl``, ids sorted: the per-pair ``metric``
    (NaN where undefined: a PIR without patches, a null IR)."""
    if metric not in TABLE_METRICS:
        raise TablesError(f"unknown metric {metric!r}; metrics: {', '.join(TABLE_METRICS)}")
    if run.pairs is None:
        raise TablesError(f"{run.folder}: no pairs.jsonl")
    fmr_ratio = _get(run.metrics, "thresholds", "fmr_ratio")
    if metric == "FMR" and not _is_number(fmr_ratio):
        raise TablesError(f"{run.folder / 'metrics.json'}: FMR per pair needs thresholds.fmr_ratio")
    per_scene: dict[str, dict[str, float]] = {}
    for line in run.pairs:
        if metric == "RR":
            value = float(bool(line["registered"]))
        else:
            raw = line["IR"] if metric in ("IR", "FMR") else line["PIR"]
            value = float(raw) if _is_number(raw) else math.nan
            if metric == "FMR" and not math.isnan(value):
                value = float(value >= float(fmr_ratio))
        per_scene.setdefault(_scene_key(str(line["scene"])), {})[str(line["pair_id"])] = value
    return {scene: (sorted(values), np.array([values[k] for k in sorted(values)], dtype=np.float64))
            for scene, values in per_scene.items()}


def _nanmean(values: np.ndarray, axis: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: NaN
        return np.nanmean(values, axis=axis)


def bootstrap_interval(
    runs: Sequence[Run], metric: str, scene: str = MEAN, resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float] | None:
    """A percentile bootstrap interval (fractions) of the runs' mean statistic over the test pairs.

    Each replicate draws each scene's pairs with replacement (a scene keeps its number of pairs); when the
    runs hold the same pairs (the seeds of one preset on one test set) the same draw is used for every run,
    else each run draws its own. A run's statistic is its scene's mean (``scene``) or the unweighted mean
    over its scenes of each scene's mean (``MEAN``), as ``metrics.json``; the replicate's value is the mean
    over the runs. None when a run has no pairs file or the statistic is undefined.
    """
    if not runs or any(run.pairs is None for run in runs):
        return None
    tables = [pair_values(run, metric) for run in runs]
    if scene != MEAN:
        tables = [{scene: table[scene]} if scene in table else {} for table in tables]
        if any(not table for table in tables):
            return None
    scenes = sorted(set().union(*tables))
    shared = all(set(table) == set(tables[0]) for table in tables) and all(
        table[s][0] == tables[0][s][0] for table in tables for s in table)
    rng = np.random.default_rng(seed)
    replicates = []
    for start in range(0, resamples, _CHUNK):
        count = min(_CHUNK, resamples - start)
        draws: dict[str, np.ndarray] = {}
        per_run = []
        for table in tables:
            scene_stats = []
            for name in scenes:
                if name not in table:
                    continue
                values = table[name][1]
                if shared:
                    if name not in draws:
                        draws[name] = rng.integers(0, len(values), size=(count, len(values)))
                    index = draws[name]
                else:
                    index = rng.integers(0, len(values), size=(count, len(values)))
                scene_stats.append(_nanmean(values[index], axis=1))  # (count,)
            per_run.append(_nanmean(np.stack(scene_stats), axis=0))  # (count,)
        replicates.append(np.mean(np.stack(per_run), axis=0))
    values = np.concatenate(replicates)
    if np.isnan(values).any():
        return None
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(values, [tail, 100.0 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class Cell:
    """One cell of ours (fractions): mean and sample std over the runs, their number, the interval."""

    mean: float | None
    std: float | None
    count: int
    interval: tuple[float, float] | None = None


def _run_value(run: Run, metric: str, scene: str) -> float | None:
    assert run.metrics is not None
    if scene == MEAN:
        value = run.metrics["overall"].get(metric)
    else:
        per_scene = {_scene_key(name): values for name, values in run.metrics["per_scene"].items()}
        value = per_scene.get(scene, {}).get(metric)
    return float(value) if _is_number(value) else None


def _cell(runs: Sequence[Run], metric: str, scene: str, resamples: int, seed: int) -> Cell:
    values = [v for v in (_run_value(run, metric, scene) for run in runs) if v is not None]
    if not values:
        return Cell(None, None, 0)
    mean = float(np.mean(values))
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    interval = bootstrap_interval(runs, metric, scene, resamples, seed) if resamples > 0 else None
    return Cell(mean, std, len(values), interval)


# ----------------------------------------------------------------------------------------------------------
# tables


@dataclass
class RowResult:
    """A table row on one dataset: ``status`` ok (has runs), missing, quoted or not built."""

    row: TableRow
    status: str
    runs: list[Run] = field(default_factory=list)
    failed: list[Run] = field(default_factory=list)
    cells: dict[tuple[str, str], Cell] = field(default_factory=dict)

    @property
    def seeds(self) -> list[int | None]:
        return sorted((run.seed for run in self.runs), key=lambda s: (s is None, s if s is not None else 0))


@dataclass(frozen=True)
class Block:
    """A group of columns: ``columns`` are ``(metric, scene key or MEAN, header)``."""

    title: str | None
    columns: tuple[tuple[str, str, str], ...]


@dataclass
class RenderedTable:
    """One table spec on one dataset, ready to render."""

    spec: TableSpec
    dataset: str
    scenes: tuple[Scene, ...]
    blocks: tuple[Block, ...]
    rows: list[RowResult]
    best: dict[tuple[str, str], float]
    notes: list[str]
    source: str


def _shown(fraction: float) -> float:
    return round(100.0 * fraction, 1)


def _scenes_of(spec: TableSpec, dataset: str, runs: Sequence[Run]) -> tuple[Scene, ...]:
    present = {_scene_key(name) for run in runs if run.ok for name in run.metrics["per_scene"]}  # type: ignore[index]
    if dataset in spec.datasets and spec.scenes:
        return spec.scenes
    labels = {scene.key: scene.label for scene in spec.scenes}
    order = [scene.key for scene in spec.scenes]
    keys = sorted(present, key=lambda key: (order.index(key) if key in order else len(order), key))
    return tuple(Scene(key, labels.get(key, key)) for key in keys)


def _blocks(spec: TableSpec, scenes: Sequence[Scene]) -> tuple[Block, ...]:
    per_scene = tuple(
        Block(f"{METRIC_TITLES[m]} (%)", (*((m, s.key, s.label) for s in scenes), (m, MEAN, "Mean")))
        for m in spec.metrics
    )
    if spec.layout == "scenes":
        return per_scene
    main = Block(None, tuple((m, MEAN, f"{m} (%)") for m in spec.metrics))
    # a 7-Scenes-style table of runs with several scenes: the per-scene numbers below the paper's layout
    return (main, *(Block(f"{block.title}, per scene", block.columns) for block in per_scene)) if len(scenes) > 1 else (main,)


def build_tables(
    spec: TableSpec,
    runs: Sequence[Run],
    datasets: Sequence[str] | None = None,
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
    source: str = "",
) -> list[RenderedTable]:
    """``spec`` on each dataset its rows have runs on (or on ``datasets``; the spec's first when none has)."""
    ours = set(spec.ablations)
    relevant = [run for run in runs if run.row in ours]
    if datasets:
        chosen = list(datasets)
    else:
        found = {run.dataset or "unknown" for run in relevant}
        chosen = [d for d in spec.datasets if d in found] + sorted(found - set(spec.datasets))
        chosen = chosen or [spec.datasets[0]]
    tables = []
    for dataset in chosen:
        on_dataset = [run for run in relevant if (run.dataset or "unknown") == dataset]
        scenes = _scenes_of(spec, dataset, on_dataset)
        blocks = _blocks(spec, scenes)
        columns = list(dict.fromkeys((m, s) for block in blocks for m, s, _ in block.columns))
        rows, notes = [], []
        for row in spec.rows:
            if row.quoted:
                rows.append(RowResult(row, "quoted"))
                continue
            mine = [run for run in on_dataset if run.row == row.ablation]
            done, failed = [run for run in mine if run.ok], [run for run in mine if not run.ok]
            result = RowResult(row, "ok" if done else ("missing" if row.built else "not built"), done, failed)
            if done:
                result.cells = {(m, s): _cell(done, m, s, resamples, seed) for m, s in columns}
            rows.append(result)
            label = f"{row.name} ({row.ablation})"
            if not mine and row.built:
                notes.append(f"{label}: missing, no run folder of model.name={row.ablation} on {dataset}")
            elif not row.built:
                notes.append(f"{label}: not built, its components do not exist yet")
            for run in failed:
                state = "missing" if not done else "a failed run beside the shown ones"
                notes.append(f"{label}: {state}, seed {run.seed}: {run.error} [{run.folder}]")
            seeds = [run.seed for run in done]
            repeated = sorted({s for s in seeds if s is not None and seeds.count(s) > 1})
            if repeated:
                notes.append(f"{label}: seed(s) {', '.join(map(str, repeated))} in more than one run folder (each counted)")
            if done and any(run.pairs is None for run in done):
                notes.append(f"{label}: no interval, a run has no pairs.jsonl (schema-1 metrics.json)")
            for run in done:
                notes.extend(f"{label}: {note} [{run.folder}]" for note in run.notes)
        best: dict[tuple[str, str], float] = {}
        for key in columns:
            shown = [_shown(r.cells[key].mean) for r in rows if r.status == "ok" and r.cells[key].mean is not None]
            if shown:
                best[key] = max(shown)
        if dataset not in spec.datasets:
            notes.insert(0, f"runs on {dataset}; the paper's numbers (in parentheses) are on "
                            f"{', '.join(spec.datasets)}")
        tables.append(RenderedTable(spec, dataset, scenes, blocks, rows, best, notes, source))
    return tables


# ----------------------------------------------------------------------------------------------------------
# rendering


def _number(fraction: float | None) -> str:
    return "-" if fraction is None else f"{100.0 * fraction:.1f}"


def _paper(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def _seeds_text(result: RowResult) -> str:
    if result.status == "missing" and result.failed:
        return "missing (failed)"
    if result.status != "ok":
        return result.status
    return ", ".join("?" if s is None else str(s) for s in result.seeds)


def _is_best(table: RenderedTable, result: RowResult, key: tuple[str, str]) -> bool:
    cell = result.cells.get(key)
    return (result.status == "ok" and cell is not None and cell.mean is not None
            and key in table.best and _shown(cell.mean) == table.best[key])


_LEGEND = ("Cells: mean ± std over seeds [95 % bootstrap interval over pairs] (the paper's number); percent; "
           "**bold**: the best of our rows per column")


def _md_cell(table: RenderedTable, result: RowResult, metric: str, scene: str) -> str:
    paper = result.row.paper_value(metric, scene)
    paper_text = f"({_paper(paper)})" if paper is not None else ""
    if result.status != "ok":
        return " ".join(filter(None, ["-", paper_text]))
    cell = result.cells[(metric, scene)]
    if cell.mean is None:
        return " ".join(filter(None, ["-", paper_text]))
    mean = _number(cell.mean)
    parts = [f"**{mean}**" if _is_best(table, result, (metric, scene)) else mean]
    if cell.std is not None:
        parts.append(f"± {100.0 * cell.std:.1f}")
    if cell.interval is not None:
        parts.append(f"[{_number(cell.interval[0])}, {_number(cell.interval[1])}]")
    if paper_text:
        parts.append(paper_text)
    return " ".join(parts)


def _row_name(result: RowResult) -> str:
    return f"{result.row.name} *(quoted)*" if result.row.quoted else result.row.name


def _count_runs(table: RenderedTable) -> int:
    return sum(len(r.runs) for r in table.rows)


def render_markdown(tables: Sequence[RenderedTable]) -> str:
    """Markdown: per table and dataset a heading, the legend, one pipe table per block, and the notes."""
    out = []
    for table in tables:
        spec = table.spec
        out.append(f"### Table {spec.number}: {spec.title} ({table.dataset})\n")
        where = f" under {table.source}" if table.source else ""
        out.append(f"Regenerated from {_count_runs(table)} run(s){where}; the paper's `{spec.label}`. {_LEGEND}; "
                   f"*(quoted)*: published numbers of another method.\n")
        for block in table.blocks:
            if block.title:
                out.append(f"**{block.title}**\n")
            headers = [spec.row_header, "Seeds", *(header for _, _, header in block.columns)]
            lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---", "---"] + ["---:"] * len(block.columns)) + "|"]
            for result in table.rows:
                cells = [_row_name(result), _seeds_text(result),
                         *(_md_cell(table, result, m, s) for m, s, _ in block.columns)]
                lines.append("| " + " | ".join(cells) + " |")
            out.append("\n".join(lines) + "\n")
        if table.notes:
            out.append("Notes:\n\n" + "\n".join(f"- {note}" for note in table.notes) + "\n")
    return "\n".join(out)


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                  "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}"}


def _tex(text: str) -> str:
    return "".join(_LATEX_SPECIAL.get(char, char) for char in text)


def _latex_cell(table: RenderedTable, result: RowResult, metric: str, scene: str) -> str:
    paper = result.row.paper_value(metric, scene)
    paper_text = rf"{{\scriptsize ({_paper(paper)})}}" if paper is not None else ""
    cell = result.cells.get((metric, scene)) if result.status == "ok" else None
    if cell is None or cell.mean is None:
        return " ".join(filter(None, ["--", paper_text]))
    mean = _number(cell.mean)
    parts = [rf"\textbf{{{mean}}}" if _is_best(table, result, (metric, scene)) else mean]
    if cell.std is not None:
        parts.append(rf"$\pm${100.0 * cell.std:.1f}")
    if cell.interval is not None:
        parts.append(rf"{{\scriptsize [{_number(cell.interval[0])}, {_number(cell.interval[1])}]}}")
    if paper_text:
        parts.append(paper_text)
    return " ".join(parts)


def render_latex(tables: Sequence[RenderedTable]) -> str:
    """LaTeX (booktabs): per table and dataset a ``table`` float in the paper's layout, the caption saying
    what the cells hold; the label is the paper's with ``:regenerated:<dataset>`` appended."""
    out = []
    for table in tables:
        spec = table.spec
        width = max(len(block.columns) for block in table.blocks)
        lines = [r"\begin{table}[h]", r"\centering", r"\footnotesize"]
        caption = (f"{_tex(spec.caption)} Regenerated on {_tex(table.dataset)} from {_count_runs(table)} run(s): "
                   r"mean $\pm$ std over seeds, [95\,\% bootstrap interval over pairs], (the paper's number); "
                   r"\textbf{bold}: the best of our rows; $^\dagger$: quoted.")
        lines += [rf"\caption{{{caption}}}", rf"\label{{{spec.label}:regenerated:{table.dataset}}}",
                  rf"\begin{{tabular}}{{l{'c' * (width + 1)}}}", r"\toprule"]
        for index, block in enumerate(table.blocks):
            headers = [_tex(spec.row_header), "Seeds", *(_tex(header) for _, _, header in block.columns)]
            if block.title:
                if index:
                    lines.append(r"\midrule")
                lines += [rf"\multicolumn{{{width + 2}}}{{c}}{{{_tex(block.title)}}} \\", r"\midrule"]
            lines += [" & ".join(headers) + r" \\", r"\midrule"]
            for result in table.rows:
                name = result.row.latex or _tex(result.row.name)
                name = rf"{name}$^\dagger$" if result.row.quoted else name
                cells = [name, _tex(_seeds_text(result)), *(_latex_cell(table, result, m, s) for m, s, _ in block.columns)]
                cells += [""] * (width - len(block.columns))
                lines.append(" & ".join(cells) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
        if table.notes:
            lines += [r"\par\smallskip{\scriptsize", *(rf"{_tex(note)}\par" for note in table.notes), "}"]
        lines.append(r"\end{table}")
        out.append("\n".join(lines) + "\n")
    return "\n".join(out)


CSV_COLUMNS = ("table", "label", "dataset", "row", "ablation", "status", "quoted", "seeds", "runs", "metric",
               "scene", "mean", "std", "ci_low", "ci_high", "paper", "best")
"""The CSV's columns: one line per table, dataset, row, metric and scene (``mean`` for the mean); numbers in
percent, empty where undefined; ``best`` 1 where the cell is bold."""


def render_csv(tables: Sequence[RenderedTable]) -> str:
    """CSV, one line per cell (:data:`CSV_COLUMNS`), then nothing else (the notes are in md / latex)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)

    def pct(value: float | None) -> str:
        return "" if value is None else f"{100.0 * value:.4f}"

    for table in tables:
        keys = list(dict.fromkeys((m, s) for block in table.blocks for m, s, _ in block.columns))
        for result in table.rows:
            for metric, scene in keys:
                cell = result.cells.get((metric, scene)) if result.status == "ok" else None
                paper = result.row.paper_value(metric, scene)
                writer.writerow([
                    table.spec.number, table.spec.label, table.dataset, result.row.name, result.row.ablation or "",
                    result.status, int(result.row.quoted), " ".join("?" if s is None else str(s) for s in result.seeds),
                    len(result.runs), metric, scene, pct(cell.mean if cell else None), pct(cell.std if cell else None),
                    pct(cell.interval[0] if cell and cell.interval else None),
                    pct(cell.interval[1] if cell and cell.interval else None),
                    "" if paper is None else f"{paper:.1f}", int(_is_best(table, result, (metric, scene))),
                ])
    return buffer.getvalue()


_RENDERERS = {"md": render_markdown, "latex": render_latex, "csv": render_csv}


def render_tables(
    sweep_dir: str | os.PathLike[str],
    tables: Sequence[int | str] | None = None,
    fmt: str = "md",
    datasets: Sequence[str] | None = None,
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> str:
    """The requested tables (default: all) of the runs under ``sweep_dir`` in ``fmt`` (md, latex, csv).

    Raises:
        TablesError: a missing sweep folder, an unknown table or format, a bad spec.
    """
    if fmt not in _RENDERERS:
        raise TablesError(f"unknown format {fmt!r}; formats: {', '.join(FORMATS)}")
    numbers = [parse_table_number(t) for t in tables] if tables else available_tables()
    numbers = list(dict.fromkeys(numbers))
    specs = [load_table_spec(number) for number in numbers]
    runs = find_runs(sweep_dir)
    rendered = [t for spec in specs for t in build_tables(spec, runs, datasets, resamples, seed, str(sweep_dir))]
    return _RENDERERS[fmt](rendered)
