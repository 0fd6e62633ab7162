"""``dmm-align sweep``: a paper table's rows x seeds as ``dmm-align train`` runs, skipped, resumed or redone.

Planning is pure (:func:`plan_sweep`): a table spec (``ablations/tables/table<N>.yaml``, :mod:`dmm_align.tables`)
gives its rows of ours (rows quoted from other methods, and rows marked ``built: false``, are left out), each
row x seed is a :class:`SweepJob` whose run folder is ``<sweep_dir>/<row>/seed<k>``: the layout
``dmm-align tables <sweep_dir>`` reads (it finds runs by their ``config.yaml``, ``model.name`` being the row).

A job selects its row through a config group, ``ablation=<row>`` for a table's rows; :func:`plan_jobs` (and
:func:`make_job`) build jobs of any group and run folders, e.g. ``model=<preset>`` in
``benchmarks/runs/<dataset>/<budget>/<preset>-s<seed>``: ``benchmarks/train_matchers.py`` trains its presets
through :func:`run_jobs`, the same machinery as ``dmm-align sweep`` (:func:`run_sweep`).

Each job has a **fingerprint** (:func:`job_fingerprint`): a hash of its fully composed and resolved train
config (composed as ``dmm-align train`` composes it) without the keys that do not change what is trained
(:data:`VOLATILE_KEYS`: the run folder, display switches), and the **code version** (:func:`code_version`:
the last commit that changed the code, :data:`CODE_PATHS`, plus ``-dirty`` when the checkout's code differs
from it; a commit of documentation or records alone leaves finished runs finished). Both go into
``<run_dir>/sweep_job.json`` when the job starts. :func:`inspect_job` compares them with a folder:

- ``finished``: ``metrics.json`` exists, training reached its budget (:func:`dmm_align.resume.finished_run`)
  and the fingerprint and code version are the folder's: skipped;
- ``resume``: the same fingerprint and code, a checkpoint, not finished: ``dmm-align train`` continues it;
- ``new``: no folder (or one of this same job that did not reach its first checkpoint: it starts over there);
- ``stale``: a folder of another config or code (or without ``sweep_job.json``): moved aside to
  ``<run_dir>.stale-<UTC time>`` (never deleted; ``dmm-align tables`` skips such folders) and run anew.

Running (:func:`run_jobs`, for a table :func:`run_sweep`): the jobs to run go into ``<sweep_dir>/plan.json``
(the sweep folder holds the plan, the status, the lock and the Hydra folders; the run folders may lie
elsewhere), and one Hydra multirun of ``dmm-align sweep-job`` (``conf/sweep_job.yaml``) runs them through a
Hydra launcher (:data:`LAUNCHERS`: ``basic`` one after another, ``joblib`` in parallel local processes,
``submitit_local`` / ``submitit_slurm`` through submitit). Each Hydra job (:func:`run_planned_job`) starts its
``dmm-align train`` as a process of its own (:func:`run_process`), output to ``<run_dir>/sweep.log``, with
``OMP_NUM_THREADS = MKL_NUM_THREADS`` = the cores over the jobs that run at once. A failed job writes
``error.txt`` (the log's last lines) and does not stop the others; ``<sweep_dir>/sweep_status.json`` records
every job's outcome.

A resumed job's ``sweep_job.json`` keeps its earlier attempts (``attempts``: when each started and the seconds
it counts, :func:`begin_attempt`): one killed (or failed) counts up to the last checkpoint saved after it
started, where the next attempt resumes; ``total_wall_s`` is their sum once the job is done (``wall_s``: the
last attempt alone).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import json
import logging
import os
import re
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from dmm_align.paths import REPO_ROOT

if TYPE_CHECKING:  # dmm_align.tables imports lightning (seconds): the job runner does not need it
    from dmm_align.tables import TableSpec

__all__ = [
    "LAUNCHERS", "JOB_STATUSES", "VOLATILE_KEYS", "CODE_PATHS", "JOB_FILE", "LOG_FILE", "PLAN_FILE", "STATUS_FILE",
    "SweepError", "SweepJob", "JobState", "JobResult", "load_spec", "plan_sweep", "plan_jobs", "make_job",
    "run_dir_of", "train_command",
    "job_config", "job_fingerprint", "fingerprint_config", "code_version", "read_job_record", "write_job_record",
    "inspect_job", "job_status", "set_aside", "parallel_jobs", "launcher_command", "run_planned_job", "run_sweep",
    "run_jobs", "run_process", "begin_attempt", "die_with_parent", "default_sweep_dir", "check_overrides",
    "config_changes", "available_cores",
]

log = logging.getLogger(__name__)

LAUNCHERS: tuple[str, ...] = ("basic", "joblib", "submitit_local", "submitit_slurm")
"""The Hydra launchers (``hydra/launcher`` options) a sweep runs its jobs with."""
JOB_STATUSES: tuple[str, ...] = ("finished", "resume", "new", "stale")
VOLATILE_KEYS: tuple[str, ...] = (
    "paths.run_dir", "paths.output_dir", "trainer.enable_progress_bar", "trainer.enable_model_summary",
    "data.progress",
)
"""Config keys left out of a fingerprint: where the run writes and what it prints, not what it trains."""
CODE_PATHS: tuple[str, ...] = ("dmm_align", "conf", "ablations", "pyproject.toml")
"""The tracked paths whose changes make the checkout ``-dirty`` (documentation and records elsewhere do not)."""
JOB_FILE = "sweep_job.json"
LOG_FILE = "sweep.log"
PLAN_FILE = "plan.json"
STATUS_FILE = "sweep_status.json"
ERROR_FILE = "error.txt"
LOCK_FILE = ".sweep.lock"
HYDRA_JOBS_DIR = ".hydra_jobs"
STALE_MARK = ".stale-"
# overrides the sweep sets itself, one value per job (besides the group a job selects its row with)
_RESERVED_KEYS = ("seed", "hydra.run.dir", "paths.run_dir")
# display switches a sweep adds (the output goes to a log file), unless the user sets them
_QUIET = ("trainer.enable_progress_bar=false", "data.progress=false")
_RUN_DIR_PLACEHOLDER = "__run_dir__"
_TAIL_LINES = 20
_HYDRA_HINT = "Set the environment variable HYDRA_FULL_ERROR=1"
# submitit's local executor kills a job after timeout_min (the plugin's default: 60); training takes longer
_SUBMITIT_LOCAL_TIMEOUT_MIN = 7 * 24 * 60
_SAFE_VALUE = re.compile(r"[\w./-]+")


class SweepError(ValueError):
    """A bad sweep request (a reserved or sweep-valued override, an unknown row or launcher, a busy folder)."""


@dataclass(frozen=True)
class SweepJob:
    """One row x seed of a sweep.

    Attributes:
        row: what the job trains, the option of config group ``group``: a table's ablation preset
            (``ablations/ablation/<row>.yaml``), or a model preset (``conf/model/<row>.yaml``).
        seed: the training seed.
        run_dir: its run folder (absolute): ``<sweep_dir>/<row>/seed<seed>`` in a table's sweep.
        overrides: the ``dmm-align train`` overrides: the user's, then ``<group>=<row>``, ``seed=`` and
            ``hydra.run.dir=``.
        group: the config group the row is an option of: ``ablation`` (a table's rows) or ``model``.
    """

    row: str
    seed: int
    run_dir: Path
    overrides: tuple[str, ...]
    group: str = "ablation"

    @property
    def name(self) -> str:
        return f"{self.row}/seed{self.seed}"


@dataclass(frozen=True)
class JobState:
    """A job's folder compared with the job: ``status`` (one of :data:`JOB_STATUSES`) and why."""

    status: str
    reason: str


@dataclass(frozen=True)
class JobResult:
    """How one job of a sweep ended (an entry of ``sweep_status.json``).

    ``status``: ``skipped`` (finished before), ``done``, ``failed`` or ``unfinished`` (the launcher did
    not start it, or it was killed); ``before``: its :class:`JobState` status when the sweep began.
    """

    row: str
    seed: int
    run_dir: str
    before: str
    status: str
    exit_code: int | None = None
    wall_s: float | None = None
    error_tail: str | None = None


# ----------------------------------------------------------------------------------------------------------
# planning


def load_spec(table: str | int | os.PathLike[str]) -> TableSpec:
    """The table spec of ``table4``, ``4`` or a spec file's path (TablesError lists the known tables)."""
    from dmm_align.tables import load_table_spec

    if isinstance(table, str) and (table.endswith((".yaml", ".yml")) or os.sep in table):
        return load_table_spec(Path(table))
    return load_table_spec(table)


def run_dir_of(sweep_dir: Path, row: str, seed: int) -> Path:
    """``<sweep_dir>/<row>/seed<seed>``."""
    return Path(sweep_dir) / row / f"seed{seed}"


def _hydra_value(text: str) -> str:
    """``text`` as a Hydra override value: as is when plain, else single-quoted."""
    if _SAFE_VALUE.fullmatch(text):
        return text
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _parse_overrides(overrides: Sequence[str]) -> list[Any]:
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    try:
        return OverridesParser.create().parse_overrides(list(overrides))
    except OverrideParseException as error:
        raise SweepError(f"bad train override: {error}") from None


def check_overrides(overrides: Sequence[str], group: str = "ablation") -> None:
    """Rejects overrides a sweep cannot take: the keys it sets per job (``seed``, the run folder and
    ``group``, the config group its jobs select their row with), sweeps, Hydra's own settings.

    Raises:
        SweepError: naming the override and what to use instead.
    """
    reserved = (*_RESERVED_KEYS, group)
    for text, override in zip(overrides, _parse_overrides(overrides)):
        key = override.key_or_group
        if key in reserved:
            where = (f"one job per {group} option and seed, each in its own run folder" if group != "ablation"
                     else "rows from the table, seeds with seeds=0,1, run folders under sweep_dir=")
            raise SweepError(f"train override {text!r}: the sweep sets {key} per job ({where})")
        if key == "hydra" or key.startswith(("hydra.", "hydra/")):
            raise SweepError(f"train override {text!r}: Hydra settings are the sweep's (launcher=, launcher.KEY=)")
        if override.is_sweep_override():
            raise SweepError(f"train override {text!r} sweeps several values: a sweep runs one config per row "
                             "and seed (seeds=0,1; run another sweep_dir for another value)")


def plan_sweep(
    table: str | int | os.PathLike[str],
    seeds: Sequence[int],
    overrides: Sequence[str],
    sweep_dir: str | os.PathLike[str],
    rows: Sequence[str] | None = None,
) -> list[SweepJob]:
    """The table's rows x seeds as jobs, row by row in the table's order.

    Args:
        table: ``table4``, ``4`` or the path of a spec YAML.
        seeds: the seeds of every row.
        overrides: ``dmm-align train`` overrides of every job (``data=``, ``experiment=``, ...).
        sweep_dir: the sweep folder; job ``(row, k)`` runs in ``<sweep_dir>/<row>/seed<k>``.
        rows: only these rows (ablation names) of the table; default all.

    Rows without an ablation preset (quoted from other methods) and rows marked ``built: false`` are left out,
    each with a logged reason.

    Raises:
        TablesError: an unknown table (the message lists the tables) or a bad spec.
        SweepError: no seeds, an unknown row, an override the sweep sets itself or that sweeps.
    """
    spec = load_spec(table)
    if not seeds or len(set(seeds)) != len(seeds):
        raise SweepError(f"seeds must be distinct integers, at least one; got {list(seeds)}")
    check_overrides(overrides)
    ours = [row.ablation for row in spec.rows if row.ablation is not None]
    if rows is not None:
        unknown = [row for row in rows if row not in ours]
        if unknown:
            raise SweepError(f"rows {unknown} are not rows of table {spec.number} ({spec.path}); its rows: "
                             f"{', '.join(ours)}")
    sweep_dir = Path(sweep_dir).absolute()
    runs = []
    for row in spec.rows:
        if row.ablation is None:
            log.info("table %d, %r: quoted from another method (no ablation preset): not run", spec.number,
                     row.name)
            continue
        if rows is not None and row.ablation not in rows:
            continue
        if not row.built:
            log.warning("table %d, %r: marked built: false in %s (its components do not exist yet): not run",
                        spec.number, row.name, spec.path)
            continue
        runs += [(row.ablation, int(seed)) for seed in seeds]
    return plan_jobs(runs, overrides, lambda row, seed: run_dir_of(sweep_dir, row, seed))


def make_job(row: str, seed: int, run_dir: str | os.PathLike[str], overrides: Sequence[str] = (),
             group: str = "ablation") -> SweepJob:
    """The job ``dmm-align train <overrides> <group>=<row> seed=<seed> hydra.run.dir=<run_dir>`` (``run_dir``
    made absolute). The overrides are not checked here (:func:`check_overrides`, :func:`plan_jobs`)."""
    run_dir = Path(run_dir).absolute()
    return SweepJob(row, int(seed), run_dir, (
        *overrides, f"{group}={row}", f"seed={int(seed)}", f"hydra.run.dir={_hydra_value(str(run_dir))}",
    ), group)


def plan_jobs(
    runs: Sequence[tuple[str, int]],
    overrides: Sequence[str],
    run_dir: Callable[[str, int], str | os.PathLike[str]],
    group: str = "ablation",
) -> list[SweepJob]:
    """One job per ``(row, seed)`` of ``runs``, in their order (:func:`make_job`).

    Args:
        runs: the rows (options of ``group``) and seeds to train.
        overrides: ``dmm-align train`` overrides of every job.
        run_dir: the run folder of a row and seed.
        group: the config group a row is an option of: ``ablation`` (a table's rows), ``model`` (presets).

    Raises:
        SweepError: a row and seed twice, an override the sweep sets itself (``group=``, ``seed=``, the run
            folder, ``hydra.*``) or that sweeps.
    """
    check_overrides(overrides, group)
    twice = sorted({f"{row} seed {seed}" for row, seed in runs if list(runs).count((row, seed)) > 1})
    if twice:
        raise SweepError(f"each row and seed runs once; twice: {', '.join(twice)}")
    return [make_job(row, seed, run_dir(row, int(seed)), overrides, group) for row, seed in runs]


def default_sweep_dir(table_number: int, overrides: Sequence[str]) -> Path:
    """``<paths.output_dir>/sweeps/table<N>``, ``paths.output_dir`` as the train config resolves it."""
    return Path(str(_compose(tuple(overrides))["paths"]["output_dir"])) / "sweeps" / f"table{table_number}"


def train_command(job: SweepJob) -> list[str]:
    """The exact ``dmm-align train`` process of ``job`` (progress bars off: its output goes to a log file)."""
    keys = {override.key_or_group for override in _parse_overrides(job.overrides)}
    quiet = [text for text in _QUIET if text.split("=", 1)[0] not in keys]
    return [sys.executable, "-m", "dmm_align.cli.main", "train", *quiet, *job.overrides]


# ----------------------------------------------------------------------------------------------------------
# fingerprints


@functools.lru_cache(maxsize=256)
def _compose(overrides: tuple[str, ...]) -> dict[str, Any]:
    """The resolved train config of ``overrides`` (Hydra settings left out), as a container."""
    from omegaconf import OmegaConf

    from dmm_align.config import compose

    train_overrides = [o for o in overrides if not o.startswith(("hydra.", "hydra/"))]
    # the run folder is Hydra's runtime value; a placeholder keeps every key that refers to it resolvable
    cfg = compose("train", [*train_overrides, f"paths.run_dir={_RUN_DIR_PLACEHOLDER}"])
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]


def job_config(job: SweepJob) -> dict[str, Any]:
    """The job's fully composed and resolved train config (``paths.run_dir`` a placeholder), as a container.

    Raises:
        hydra.errors.HydraException: the overrides do not compose (the message names the key or option).
    """
    return json.loads(json.dumps(_compose(job.overrides)))  # a copy: the cached one stays as composed


def _drop(document: dict[str, Any], dotted: str) -> None:
    *parents, last = dotted.split(".")
    for key in parents:
        document = document.get(key)  # type: ignore[assignment]
        if not isinstance(document, dict):
            return
    document.pop(last, None)


def _relative_to_repo(value: Any) -> Any:
    """Absolute paths in the checkout as ``<repo>/...``: the same run config in another checkout is the same."""
    root = str(REPO_ROOT)
    if isinstance(value, dict):
        return {key: _relative_to_repo(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_relative_to_repo(item) for item in value]
    if isinstance(value, str) and (value == root or value.startswith(root + os.sep)):
        return "<repo>" + value[len(root):]
    return value


def fingerprint_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """What a fingerprint hashes: ``config`` without ``hydra`` and :data:`VOLATILE_KEYS`, repo paths relative."""
    document = json.loads(json.dumps(config))
    document.pop("hydra", None)
    for key in VOLATILE_KEYS:
        _drop(document, key)
    return _relative_to_repo(document)


def _hash(document: Mapping[str, Any]) -> str:
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def job_fingerprint(job: SweepJob) -> str:
    """16 hex digits of the sha256 of the job's :func:`fingerprint_config` (as sorted JSON)."""
    return _hash(fingerprint_config(job_config(job)))


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True,
                          timeout=30).stdout.strip()


def code_version(root: Path = REPO_ROOT) -> str:
    """The last commit that changed :data:`CODE_PATHS` (``git log -1 -- <paths>``), plus ``-dirty`` when the
    checkout's tracked code differs from it; outside a git checkout ``dmm-align <package version>``."""
    try:
        if Path(_git(root, "rev-parse", "--show-toplevel")).resolve() != root.resolve():
            raise subprocess.SubprocessError  # the package sits inside some other repository
        head = _git(root, "log", "-1", "--format=%H", "--", *CODE_PATHS) or _git(root, "rev-parse", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS)
    except (OSError, subprocess.SubprocessError):
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"dmm-align {version('dmm-align')}"
        except PackageNotFoundError:
            return "dmm-align unknown"
    return f"{head}-dirty" if dirty else head


def _flat(document: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(document, dict):
        return {prefix: document}
    out: dict[str, Any] = {}
    for key, value in document.items():
        out.update(_flat(value, f"{prefix}.{key}" if prefix else str(key)))
    return out


def config_changes(old: Mapping[str, Any], new: Mapping[str, Any], limit: int = 4) -> str:
    """The keys whose values differ, as ``key: old -> new`` (at most ``limit``, then how many more)."""
    before, after = _flat(fingerprint_config(old)), _flat(fingerprint_config(new))
    keys = sorted(k for k in before.keys() | after.keys() if before.get(k, "<absent>") != after.get(k, "<absent>"))
    shown = [f"{k}: {before.get(k, '<absent>')!r} -> {after.get(k, '<absent>')!r}" for k in keys[:limit]]
    more = f" and {len(keys) - limit} more" if len(keys) > limit else ""
    return "; ".join(shown) + more if shown else "(no key differs: fingerprint of another format)"


# ----------------------------------------------------------------------------------------------------------
# job folders


def _utc(timestamp: float | None = None) -> str:
    return datetime.fromtimestamp(time.time() if timestamp is None else timestamp, timezone.utc).strftime(
        "%Y%m%dT%H%M%SZ")


def _write_json(path: Path, document: Any) -> None:
    """Writes ``document`` to ``path`` atomically (a temporary file moved over it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(document, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def read_job_record(run_dir: Path) -> dict[str, Any] | None:
    """The folder's ``sweep_job.json``; None when absent or unreadable."""
    try:
        document = json.loads((Path(run_dir) / JOB_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return document if isinstance(document, dict) else None


def write_job_record(run_dir: Path, record: Mapping[str, Any]) -> None:
    """Writes the folder's ``sweep_job.json`` (atomically)."""
    _write_json(Path(run_dir) / JOB_FILE, dict(record))


def inspect_job(job: SweepJob, fingerprint: str | None = None, commit: str | None = None) -> JobState:
    """The job's folder compared with the job (see the module docstring for the four statuses).

    Args:
        job: the job.
        fingerprint: its :func:`job_fingerprint` (computed when None).
        commit: the current :func:`code_version` (computed when None).
    """
    run_dir = job.run_dir
    if not run_dir.is_dir() or not any(run_dir.iterdir()):
        return JobState("new", "no run folder yet")
    record = read_job_record(run_dir)
    if record is None:
        return JobState("stale", f"the folder has no readable {JOB_FILE}: not a run of this sweep")
    fingerprint = job_fingerprint(job) if fingerprint is None else fingerprint
    commit = code_version() if commit is None else commit
    if record.get("fingerprint") != fingerprint:
        changes = config_changes(record.get("config") or {}, job_config(job))
        return JobState("stale", f"its config differs ({changes})")
    if record.get("commit") != commit:
        return JobState("stale", f"it ran on code {record.get('commit')}, the checkout is {commit}")
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    if (run_dir / "metrics.json").is_file():
        from omegaconf import OmegaConf

        from dmm_align.resume import finished_run

        try:
            finished = finished_run(OmegaConf.create(job_config(job)), run_dir, checkpoint)
        except ValueError as error:  # an unreadable metrics.json: nothing to trust in the folder
            return JobState("stale", f"metrics.json unreadable ({error})")
        if finished is not None:
            return JobState("finished", "metrics.json, training at its budget")
    if checkpoint.is_file():
        return JobState("resume", "a checkpoint, training not finished")
    return JobState("new", "the folder of this job has no checkpoint yet: starts again there")


def job_status(job: SweepJob) -> str:
    """``finished``, ``resume``, ``new`` or ``stale``: :func:`inspect_job`'s status."""
    return inspect_job(job).status


def set_aside(run_dir: Path) -> Path:
    """Moves a stale run folder to ``<run_dir>.stale-<UTC time>`` (a free name); returns where it went."""
    run_dir = Path(run_dir)
    target = run_dir.with_name(f"{run_dir.name}{STALE_MARK}{_utc()}")
    suffix = 1
    while target.exists():
        target = run_dir.with_name(f"{run_dir.name}{STALE_MARK}{_utc()}-{suffix}")
        suffix += 1
    os.replace(run_dir, target)
    return target


# ----------------------------------------------------------------------------------------------------------
# running one job (inside a Hydra job of `dmm-align sweep-job`)


_PR_SET_PDEATHSIG = 1  # prctl option: the signal a process gets when its parent dies


def die_with_parent() -> None:
    """Makes the calling (child) process receive SIGTERM when its parent dies (Linux; elsewhere a no-op):
    a killed sweep stops its training runs, whose last checkpoints stay for the resume."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity: a SLURM allocation's, not the node's), else
    ``os.cpu_count()``."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _tail(path: Path, start: int, lines: int = _TAIL_LINES) -> str:
    """The last ``lines`` lines of ``path`` written after byte ``start``."""
    try:
        with path.open("rb") as handle:
            handle.seek(start)
            text = handle.read().decode("utf-8", errors="replace")
    except OSError as error:
        return f"({path} unreadable: {error})"
    # Hydra's closing hint would be the last line, the one `dmm-align tables` shows: the error is more useful
    kept = [line.rstrip() for line in text.splitlines() if line.strip() and not line.startswith(_HYDRA_HINT)]
    return "\n".join(kept[-lines:]) or "(no output)"


def run_process(command: Sequence[str], log: TextIO, threads: int, cwd: str | os.PathLike[str] | None = None,
                env: Mapping[str, str] | None = None) -> tuple[int, float]:
    """Runs ``command`` with ``OMP_NUM_THREADS = MKL_NUM_THREADS = threads``, its output (stdout and stderr)
    appended to the open file ``log``; the process dies with its caller (:func:`die_with_parent`).

    Args:
        command: the process and its arguments.
        log: an open text file (flushed before the process starts).
        threads: the torch threads of the process.
        cwd: its working folder (default this process's).
        env: variables added to this process's environment.

    Returns:
        ``(exit code, wall seconds)``; the exit code is 127 (the reason written to ``log``) when the process
        could not start.
    """
    env = {**os.environ, **(env or {}), "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           "PYTHONUNBUFFERED": "1"}
    log.flush()
    started = time.perf_counter()
    try:
        code = subprocess.run(list(command), stdout=log, stderr=subprocess.STDOUT, env=env, check=False,
                              cwd=cwd or None, preexec_fn=die_with_parent).returncode
    except OSError as error:
        log.write(f"could not start {command[0]}: {error}\n")
        code = 127
    return code, time.perf_counter() - started


def begin_attempt(attempts: Sequence[Mapping[str, Any]], checkpoint: Path, now: float | None = None
                  ) -> list[dict[str, Any]]:
    """A run's attempts (``{"started": epoch s, "counted_s": s}``), with a new one started at ``now``.

    An earlier attempt not counted yet (``counted_s`` None: killed, or failed) counts up to ``checkpoint``'s
    modification time when that checkpoint was saved after the attempt started (the new attempt resumes
    there; the steps after it are trained, and counted, again), else 0 s. The new attempt's ``counted_s`` is
    None until it ends (the caller sets its wall seconds when it succeeds).
    """
    now = time.time() if now is None else now
    saved_at = checkpoint.stat().st_mtime if checkpoint.is_file() else None
    out = []
    for attempt in attempts:
        attempt = dict(attempt)
        if attempt.get("counted_s") is None:
            reached = saved_at is not None and saved_at > attempt["started"]
            attempt["counted_s"] = round(saved_at - attempt["started"], 1) if reached else 0.0
        out.append(attempt)
    return [*out, {"started": now, "counted_s": None}]


def _earlier_attempts(run_dir: Path, fingerprint: str, commit: str) -> list[dict[str, Any]]:
    """The attempts in the folder's ``sweep_job.json`` when it is a record of this job and code (a resume)."""
    record = read_job_record(run_dir) or {}
    if record.get("fingerprint") != fingerprint or record.get("commit") != commit:
        return []
    return [a for a in record.get("attempts") or [] if isinstance(a, dict) and "started" in a]


def run_planned_job(plan_path: Path, index: int) -> int:
    """Runs job ``index`` of a ``plan.json``: its training process, logged to ``<run_dir>/sweep.log``.

    Writes ``sweep_job.json`` (fingerprint, code version, config, command, attempts) when it starts and adds
    the outcome (exit code, wall seconds, the log's last lines on failure; once done, ``total_wall_s`` over
    its attempts, :func:`begin_attempt`) when it ends; a failed job also writes
    ``error.txt`` (what ``dmm-align tables`` shows for a missing row). Never raises for a failed training:
    the launcher runs the other jobs.

    Returns:
        The training process's exit code (1 when it ran but wrote no ``metrics.json``; 127 when it could not
        start).
    """
    plan = json.loads(Path(plan_path).read_text(encoding="utf-8"))
    entry = plan["jobs"][index]
    run_dir = Path(entry["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / ERROR_FILE).unlink(missing_ok=True)  # a previous attempt's; this attempt writes its own
    threads = plan.get("threads") or max(1, available_cores() // max(1, int(plan.get("parallel", 1))))
    commit = code_version()  # the code this run trains with (the checkout may have changed since the plan)
    if commit != plan["commit"]:
        log.warning("%s/seed%s: the code changed since the sweep started (%s, now %s)", entry["row"], entry["seed"],
                    plan["commit"], commit)
    attempts = begin_attempt(_earlier_attempts(run_dir, entry["fingerprint"], commit),
                             run_dir / "checkpoints" / "last.ckpt")
    record = {
        "schema": 1, "plan_id": plan["plan_id"], "row": entry["row"], "seed": entry["seed"],
        "run_dir": str(run_dir),
        "fingerprint": entry["fingerprint"], "commit": commit, "overrides": entry["overrides"],
        "command": entry["command"], "threads": threads, "host": socket.gethostname(), "started_utc": _utc(),
        "state": "running", "attempts": attempts, "config": entry["config"],
    }
    write_job_record(run_dir, record)
    log_path = run_dir / LOG_FILE
    with log_path.open("a", encoding="utf-8") as handle:
        handle.write(f"=== {_utc()} {entry['row']} seed {entry['seed']} ({entry['before']}; {threads} threads) on "
                     f"{socket.gethostname()}\n")
        for note in entry.get("notes", []):
            handle.write(f"=== {note}\n")
        handle.write(f"=== {shlex.join(entry['command'])}\n")
        handle.flush()
        start = handle.tell()  # this attempt's output starts here (the tail of a failure is taken from it)
        log.info("%s/seed%s: started (%d threads), log %s", entry["row"], entry["seed"], threads, log_path)
        code, wall = run_process(entry["command"], handle, threads, cwd=plan.get("cwd"))
        if code == 0 and not (run_dir / "metrics.json").is_file():
            handle.write("exit code 0 but no metrics.json (test_after_fit=false?): the table has no numbers\n")
            code = 1
        handle.flush()
        tail = _tail(log_path, start) if code != 0 else None
        handle.write(f"=== {_utc()} exit code {code} after {wall:.1f} s\n")
    record.update(state="done" if code == 0 else "failed", exit_code=code, wall_s=round(wall, 1),
                  finished_utc=_utc())
    if code == 0:  # a failed attempt counts up to its last checkpoint when the job runs again
        attempts[-1]["counted_s"] = round(wall, 1)
        record["total_wall_s"] = round(sum(a["counted_s"] for a in attempts), 1)
    if code != 0:
        record["error_tail"] = tail
        (run_dir / ERROR_FILE).write_text(f"dmm-align train exited with code {code}; last lines of {log_path}:\n"
                                          f"{tail}\n", encoding="utf-8")
        log.error("%s/seed%s: FAILED (exit code %d) after %.0f s; see %s", entry["row"], entry["seed"], code, wall,
                  log_path)
    else:
        log.info("%s/seed%s: done in %.0f s", entry["row"], entry["seed"], wall)
    write_job_record(run_dir, record)
    return code


# ----------------------------------------------------------------------------------------------------------
# the sweep


@contextlib.contextmanager
def _locked(sweep_dir: Path) -> Iterator[None]:
    """Holds ``<sweep_dir>/.sweep.lock``: a second sweep of the same folder would train the same runs twice."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    sweep_dir.mkdir(parents=True, exist_ok=True)
    with open(sweep_dir / LOCK_FILE, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise SweepError(f"another sweep is running on {sweep_dir} "
                             f"(it holds {sweep_dir / LOCK_FILE})") from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def parallel_jobs(launcher: str, jobs: int, to_run: int) -> int:
    """How many training processes run at once on one machine (what the cores are divided by)."""
    if launcher in ("basic", "submitit_slurm"):  # one after another; or each in its own allocation
        return 1
    return max(1, min(jobs, to_run))


def launcher_command(plan_path: Path, indices: Sequence[int], launcher: str, jobs: int, hydra_dir: Path,
                     launcher_overrides: Sequence[str] = ()) -> list[str]:
    """The ``dmm-align sweep-job`` multirun that runs ``indices`` of the plan through ``launcher``.

    ``jobs`` is the parallelism: joblib's ``n_jobs``; for ``submitit_local`` the batch size (the local executor
    starts a batch's jobs at once); for ``submitit_slurm`` the array's ``array_parallelism``.
    ``launcher_overrides`` (``launcher.KEY=VALUE`` of the command line) set ``hydra.launcher.KEY``.
    """
    if launcher not in LAUNCHERS:
        raise SweepError(f"unknown launcher {launcher!r}; launchers: {', '.join(LAUNCHERS)}")
    own = [o.split("=", 1)[0] for o in launcher_overrides]
    extra = [f"hydra.launcher.{o}" for o in launcher_overrides]
    parallel = parallel_jobs(launcher, jobs, len(indices))
    if launcher == "joblib":
        extra.insert(0, f"hydra.launcher.n_jobs={parallel}")
    elif launcher == "submitit_local":
        extra.insert(0, f"hydra.sweeper.max_batch_size={max(1, min(jobs, len(indices)))}")
        if "timeout_min" not in own:
            extra.insert(0, f"hydra.launcher.timeout_min={_SUBMITIT_LOCAL_TIMEOUT_MIN}")
    elif launcher == "submitit_slurm" and jobs > 1:
        extra.insert(0, f"hydra.launcher.array_parallelism={jobs}")
    return [
        sys.executable, "-m", "dmm_align.cli.main", "sweep-job", "-m", f"job={','.join(map(str, indices))}",
        f"plan={_hydra_value(str(plan_path))}", f"hydra/launcher={launcher}",
        f"hydra.sweep.dir={_hydra_value(str(hydra_dir))}", *extra,
    ]


def _plan_entry(index: int, job: SweepJob, fingerprint: str, config: dict[str, Any], state: JobState,
                notes: list[str]) -> dict[str, Any]:
    return {
        "index": index, "row": job.row, "group": job.group, "seed": job.seed, "run_dir": str(job.run_dir),
        "overrides": list(job.overrides), "command": train_command(job), "fingerprint": fingerprint,
        "before": state.status, "reason": state.reason, "notes": notes, "config": config,
    }


def _ended(plan: dict[str, Any], entry: dict[str, Any]) -> bool:
    """Whether the job of ``entry`` ran in this plan and ended (its record has this plan's exit code)."""
    record = read_job_record(Path(entry["run_dir"])) or {}
    return record.get("plan_id") == plan["plan_id"] and record.get("exit_code") is not None


def _result(plan: dict[str, Any], entry: dict[str, Any], ran: set[int], launcher_code: int | None,
            hydra_dir: Path) -> JobResult:
    common = {key: entry[key] for key in ("row", "seed", "run_dir", "before")}
    record = read_job_record(Path(entry["run_dir"])) or {}
    if entry["index"] not in ran:
        return JobResult(**common, status="skipped", wall_s=record.get("wall_s"))
    if record.get("plan_id") == plan["plan_id"] and record.get("exit_code") is not None:
        code = int(record["exit_code"])
        return JobResult(**common, status="done" if code == 0 else "failed", exit_code=code,
                         wall_s=record.get("wall_s"), error_tail=record.get("error_tail"))
    started = record.get("plan_id") == plan["plan_id"]
    why = ("it started but did not end (killed?)" if started else "it did not start") + (
        f"; the launcher's exit code: {launcher_code}; see {hydra_dir}")
    return JobResult(**common, status="unfinished", error_tail=why)


def _collect(plan: dict[str, Any], ran: set[int], launcher_code: int | None, hydra_dir: Path) -> list[JobResult]:
    return [_result(plan, entry, ran, launcher_code, hydra_dir) for entry in plan["jobs"]]


def _status_document(plan: dict[str, Any], results: Sequence[JobResult], finished: bool,
                     about: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "schema": 1, "plan_id": plan["plan_id"], **about,
        "sweep_dir": plan["sweep_dir"], "commit": plan["commit"], "launcher": plan["launcher"],
        "started_utc": plan["created_utc"], "finished_utc": _utc() if finished else None,
        "jobs": [vars(result) for result in results],
    }


def run_sweep(
    jobs: Sequence[SweepJob],
    sweep_dir: Path,
    spec: TableSpec,
    launcher: str = "basic",
    parallel: int = 1,
    threads: int | None = None,
    launcher_overrides: Sequence[str] = (),
    dry_run: bool = False,
    out: TextIO | None = None,
) -> list[JobResult]:
    """A table's jobs (:func:`plan_sweep`) through :func:`run_jobs`, ``plan.json`` and ``sweep_status.json``
    naming the table (``table``: its number, ``spec``: its spec file)."""
    return run_jobs(jobs, sweep_dir, launcher, parallel, threads, launcher_overrides, dry_run, out,
                    about={"table": spec.number, "spec": str(spec.path)})


def run_jobs(
    jobs: Sequence[SweepJob],
    sweep_dir: Path,
    launcher: str = "basic",
    parallel: int = 1,
    threads: int | None = None,
    launcher_overrides: Sequence[str] = (),
    dry_run: bool = False,
    out: TextIO | None = None,
    about: Mapping[str, Any] | None = None,
    cwd: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    on_result: Callable[[SweepJob, JobResult], None] | None = None,
    poll_s: float = 10.0,
) -> list[JobResult]:
    """Runs the unfinished ``jobs`` through ``launcher`` and returns every job's outcome, in the jobs' order.

    Stale folders are moved aside first; finished jobs are skipped. Writes ``<sweep_dir>/plan.json`` and
    ``<sweep_dir>/sweep_status.json`` (also before the launch, every job ``pending``). ``dry_run``: prints
    each job's status and command, and the launcher's command; changes nothing.

    Args:
        jobs: from :func:`plan_sweep` or :func:`plan_jobs`; their run folders may lie anywhere.
        sweep_dir: the sweep's folder: its plan, status, lock and Hydra folders (``.hydra_jobs``).
        launcher: one of :data:`LAUNCHERS`.
        parallel: jobs at once (joblib's ``n_jobs``; see :func:`launcher_command`).
        threads: torch threads per job; default the cores over the jobs that run at once.
        launcher_overrides: ``KEY=VALUE`` settings of the launcher (``hydra.launcher.KEY``).
        dry_run: only print.
        out: where a dry run prints (default stdout).
        about: what the jobs are, written into ``plan.json`` and ``sweep_status.json`` (a table's number and
            spec, a script's name and budget, ...).
        cwd: the working folder of the launcher and the training processes (default this process's).
        env: variables added to the environment of the launcher (and so of the training processes).
        on_result: called once per job with its outcome as soon as it is known: a finished job's before the
            launch, a job that ran when its ``sweep_job.json`` has this sweep's exit code (looked at every
            ``poll_s`` seconds while the launcher runs), the rest (not started, killed) after the launcher
            ends, once ``sweep_status.json`` is written. A caller records each run as it ends this way.
        poll_s: seconds between two looks at the running jobs' records (with ``on_result``).

    Raises:
        SweepError: another sweep holds the folder, an unknown launcher.
    """
    if launcher not in LAUNCHERS:
        raise SweepError(f"unknown launcher {launcher!r}; launchers: {', '.join(LAUNCHERS)}")
    about = dict(about or {})
    cwd = str(cwd or os.getcwd())
    sweep_dir = Path(sweep_dir).absolute()
    context = contextlib.nullcontext() if dry_run else _locked(sweep_dir)
    with context:
        commit = code_version()
        plan_id = f"{_utc()}-{secrets.token_hex(2)}"
        entries = []
        for index, job in enumerate(jobs):
            config, fingerprint = job_config(job), job_fingerprint(job)
            state, notes = inspect_job(job, fingerprint, commit), []
            if state.status == "stale" and not dry_run:
                moved = set_aside(job.run_dir)
                notes.append(f"the previous folder was stale ({state.reason}): moved to {moved}")
                log.warning("%s: stale (%s): moved aside to %s; it runs anew", job.name, state.reason, moved)
            entries.append(_plan_entry(index, job, fingerprint, config, state, notes))
        to_run = [entry["index"] for entry in entries if entry["before"] != "finished"]
        hydra_dir = sweep_dir / HYDRA_JOBS_DIR / plan_id
        plan_path = sweep_dir / PLAN_FILE
        plan = {
            "schema": 1, "plan_id": plan_id, **about, "sweep_dir": str(sweep_dir),
            "commit": commit, "launcher": launcher, "parallel": parallel_jobs(launcher, parallel, len(to_run)),
            "threads": threads, "cwd": cwd, "created_utc": _utc(), "jobs": entries,
        }
        command = (launcher_command(plan_path, to_run, launcher, parallel, hydra_dir, launcher_overrides)
                   if to_run else None)
        if dry_run:
            out = sys.stdout if out is None else out
            for entry in entries:
                print(f"{entry['row']} seed {entry['seed']}: {entry['before']} ({entry['reason']})", file=out)
                if entry["before"] != "finished":
                    print(f"  {shlex.join(entry['command'])}", file=out)
            print(f"launcher ({launcher}): {shlex.join(command) if command else 'nothing to run'}", file=out)
            return [JobResult(e["row"], e["seed"], e["run_dir"], e["before"], "dry run") for e in entries]
        _write_json(plan_path, plan)
        pending = [JobResult(e["row"], e["seed"], e["run_dir"], e["before"],
                             "pending" if e["index"] in to_run else "skipped") for e in entries]
        _write_json(sweep_dir / STATUS_FILE, _status_document(plan, pending, False, about))
        launcher_code = None
        reported: set[int] = set()

        def report(final: bool) -> None:
            """Calls on_result for the jobs whose outcome is known now (every job when ``final``)."""
            for entry in entries if on_result is not None else ():
                index = entry["index"]
                if index in reported or (index in to_run and not final and not _ended(plan, entry)):
                    continue
                reported.add(index)
                on_result(jobs[index], _result(plan, entry, set(to_run), launcher_code, hydra_dir))

        report(final=False)  # the finished jobs, skipped
        if command:
            log.info("%d of %d jobs to run (%s launcher): %s", len(to_run), len(entries), launcher,
                     shlex.join(command))
            sys.stdout.flush()
            # the sweep starts no threads, so preexec_fn is safe here
            process = subprocess.Popen(command, cwd=cwd, env={**os.environ, **(env or {})},
                                       preexec_fn=die_with_parent)  # noqa: PLW1509
            try:
                while launcher_code is None:
                    try:
                        launcher_code = process.wait(timeout=poll_s)
                    except subprocess.TimeoutExpired:
                        report(final=False)
            except KeyboardInterrupt:  # record what ended; the rest resumes when the sweep is run again
                log.warning("interrupted: run the same command again to continue")
                process.kill()
                process.wait()
                launcher_code = 130
            except BaseException:  # on_result failed: the launcher does not go on unwatched
                process.kill()
                process.wait()
                raise
        results = _collect(plan, set(to_run), launcher_code, hydra_dir)
        _write_json(sweep_dir / STATUS_FILE, _status_document(plan, results, True, about))
        report(final=True)
        return results
