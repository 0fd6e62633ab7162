"""Small helpers shared by the benchmark scripts: where they ran, on which commit, and how they write.

    from _common import git_commit, machine_info, markdown_table, write_json

Scripts in this folder put the folder on ``sys.path`` and import this file by name (it is not part of the
``dmm_align`` package).

Every script that writes records calls :func:`require_committed_code` first, so that a record always names
the commit of the code that made it: on uncommitted changes it stops before any work, unless the user passes
``--allow-dirty`` and sends the records elsewhere (:func:`add_allow_dirty` adds the flag).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Callable

__all__ = [
    "machine_info", "git_commit", "is_committed", "is_record_path", "modified_files",
    "require_committed_code", "add_allow_dirty", "write_json", "append_record", "markdown_table",
    "model_for_training", "training_run_dir",
]

ROOT = Path(__file__).resolve().parents[1]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def machine_info() -> str:
    """One line describing the machine: CPU model, core count, torch version and torch's thread count.

    The thread count is read when called, so call this after ``torch.set_num_threads``.

    Example:
        >>> machine_info()  # doctest: +SKIP
        'Intel(R) Xeon(R) Processor, 2 cores, torch 2.13.0+cpu, 2 torch threads'
    """
    import torch

    threads = torch.get_num_threads()
    return f"{_cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, {threads} torch threads"


# What the scripts write, relative to the repository root: changes there are records, not code. README.md is
# one because scripts/register_testset.py writes its register-results block (the rest of it is prose).
RECORD_PATHS = ("benchmarks/results", "benchmarks/README.md", "README.md")
RESULTS = ROOT / "benchmarks" / "results"
RUNS = ROOT / "benchmarks" / "runs"


def training_run_dir(dataset: str, budget: str, preset: str, seed: int, runs: Path = RUNS) -> Path:
    """The folder of one ``benchmarks/train_matchers.py`` run and its checkpoints:
    ``<runs>/<dataset>/<budget>/<preset>-s<seed>``, ``runs`` by default ``benchmarks/runs``."""
    return runs / dataset / budget / f"{preset}-s{seed}"


def _git(root: Path, *args: str) -> str:
    """``git <args>`` in ``root``; its stdout, unstripped (a ``git status --porcelain`` line may start with
    a space)."""
    result = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True, timeout=30)
    return result.stdout


def modified_files(root: Path = ROOT) -> list[str]:
    """``git status --porcelain --untracked-files=no`` lines of the tracked files with uncommitted changes
    (staged or not), the records (``RECORD_PATHS``) left out, e.g. ``[" M dmm_align/models/module.py"]``.

    Raises:
        OSError, subprocess.SubprocessError: git is missing or ``root`` is not in a checkout.
    """
    excluded = [f":(exclude){path}" for path in RECORD_PATHS]
    status = _git(root, "status", "--porcelain", "--untracked-files=no", "--", ".", *excluded)
    return [line for line in status.splitlines() if line.strip()]


def git_commit(root: Path = ROOT) -> str:
    """``git rev-parse --short HEAD`` of the repository, plus ``-dirty`` when tracked files have changes.

    Untracked files and the benchmark records (``RECORD_PATHS``: results the scripts write while a sweep
    runs, between its runs) do not count. Returns ``unknown`` outside a git checkout.
    """
    try:
        commit = _git(root, "rev-parse", "--short", "HEAD").strip()
        dirty = bool(modified_files(root))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit


def is_committed(commit: str) -> bool:
    """Whether a :func:`git_commit` names committed code: neither ``-dirty`` nor ``unknown``."""
    return commit != "unknown" and not commit.endswith("-dirty")


def is_record_path(path: Path, root: Path = ROOT) -> bool:
    """Whether writing ``path`` would change the committed records (a path under ``RECORD_PATHS``)."""
    path = Path(path).resolve()
    return any(path == (root / record).resolve() or (root / record).resolve() in path.parents
               for record in RECORD_PATHS)


def require_committed_code(allow_dirty: bool, writes: Sequence[Path] = (), redirect: str = "--out DIR",
                           root: Path = ROOT) -> str:
    """The commit of the code about to run (:func:`git_commit`); stops the script before any work when its
    records could not name that code.

    Without ``allow_dirty``, uncommitted changes to tracked files outside ``RECORD_PATHS`` (or no git
    checkout at all) end the script with a message listing the modified files. With it the script runs on
    them, but its records must stay out of the committed ones: every path of ``writes`` (what the script
    is about to write) must then lie outside ``RECORD_PATHS``, and ``redirect`` names the option that moves
    them. Checked at the start because a benchmark can run for hours: refusing its record at the end would
    waste them.

    Raises:
        SystemExit: the code is not committed and ``allow_dirty`` is false, or it is allowed and a path of
            ``writes`` is a record path.
    """
    commit = git_commit(root)
    if is_committed(commit):
        return commit
    if not allow_dirty:
        if commit == "unknown":
            raise SystemExit(f"error: {root} is not a git checkout (or git failed), so the records could not "
                             "name the code that made them; run from a checkout, or pass --allow-dirty (the "
                             f"records then go outside benchmarks/results: {redirect})")
        changes = "\n".join(f"  {line}" for line in modified_files(root))
        raise SystemExit(
            "error: the code has uncommitted changes, so the records could not name the code that made "
            f"them:\n{changes}\ncommit them first (changes under {', '.join(RECORD_PATHS)} do not count), or "
            f"pass --allow-dirty to run anyway, the records written outside benchmarks/results ({redirect})"
        )
    inside = [str(path) for path in writes if is_record_path(path, root)]
    if inside:
        raise SystemExit(f"error: --allow-dirty: the records of code that is not committed ({commit}) must "
                         f"not go into the committed ones, but this run would write {', '.join(inside)}; "
                         f"send them elsewhere with {redirect}")
    return commit


def add_allow_dirty(parser: Any, redirect: str = "--out DIR") -> None:
    """Adds ``--allow-dirty``, the flag :func:`require_committed_code` reads, to an ``argparse`` parser;
    ``redirect`` is the option that sends the script's records elsewhere, named in the help."""
    parser.add_argument(
        "--allow-dirty", action="store_true",
        help="run although tracked code has uncommitted changes (refused at the start otherwise); the "
             f"records must then go outside benchmarks/results ({redirect}), because every record there "
             "names the commit of the code that made it",
    )


def write_json(path: str | Path, payload: Any) -> None:
    """Writes ``payload`` as indented JSON, atomically (a temporary file in the same folder, then a rename).

    Creates the parent folder. A reader never sees a half-written file, and a crash leaves the old one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump(payload, handle, indent=2)
            handle.write("\n")
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private; give it the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def append_record(
    path: str | Path, record: dict[str, Any], replaces: Callable[[dict[str, Any]], bool] | None = None
) -> list[dict[str, Any]]:
    """Appends ``record`` to the JSON list at ``path`` (created when absent) and writes it back atomically.

    Records for which ``replaces`` is true are dropped first. Not locked: one writer per file at a time.

    Returns:
        All records, as written.
    """
    path = Path(path)
    records = json.loads(path.read_text()) if path.is_file() else []
    records = [r for r in records if replaces is None or not replaces(r)] + [record]
    write_json(path, records)
    return records


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """A GitHub Markdown table (no trailing newline); cells are ``str()``-ed and ``|`` is escaped.

    Example:
        >>> print(markdown_table(["stage", "ms"], [["image", "12.3"]]))
        | stage | ms |
        | --- | --- |
        | image | 12.3 |
    """

    def line(cells: list[Any]) -> str:
        return "| " + " | ".join(str(cell).replace("|", "\\|") for cell in cells) + " |"

    for row in rows:
        if len(row) != len(headers):
            raise ValueError(f"row {row!r} has {len(row)} cells for {len(headers)} headers")
    return "\n".join([line(headers), line(["---"] * len(headers)), *(line(row) for row in rows)])


def matmul_rate(threads: int, size: int = 1024, repeats: int = 40,
                reduce: Callable[[list[float]], float] = min) -> float:
    """This CPU's float32 matrix-product rate in FLOP/s at ``threads`` threads, from ``repeats`` products:
    the fastest one by default (a floor is a bound, so it takes the best the CPU showed), or another reduction
    of their times (``statistics.median``: how fast the machine runs now, on a shared machine)."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(5):
        a @ b
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * size**3 / reduce(times)


def model_for_training(cfg: Any) -> tuple[Any, Any]:
    """The datamodule (set up for fitting) and the model of a composed train config, the point backbone's
    neighbour caps calibrated on the training clouds as ``dmm-align train`` does at fit start."""
    from hydra.utils import instantiate

    from dmm_align.tasks import build_model

    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("fit")
    model = build_model(cfg)
    calibrate = getattr(model.point_backbone, "calibrate", None)
    if calibrate is not None:
        calibrate(datamodule.dataset("train").points_iter(limit=200))
    return datamodule, model
