"""Small helpers shared by the benchmark scripts: where they ran, on which commit, and how they write.

    from _common import git_commit, machine_info, markdown_table, write_json

Scripts in this folder put the folder on ``sys.path`` and import this file by name (it is not part of the
``dmm_align`` package).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = [
    "machine_info", "git_commit", "write_json", "append_record", "markdown_table", "model_for_training",
    "training_run_dir",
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


RECORD_PATHS = ("benchmarks/results", "benchmarks/README.md")


def training_run_dir(dataset: str, budget: str, preset: str, seed: int) -> Path:
    """The folder of one ``benchmarks/train_matchers.py`` run and its checkpoints:
    ``benchmarks/runs/<dataset>/<budget>/<preset>-s<seed>``."""
    return ROOT / "benchmarks" / "runs" / dataset / budget / f"{preset}-s{seed}"


def git_commit(root: Path = ROOT) -> str:
    """``git rev-parse --short HEAD`` of the repository, plus ``-dirty`` when tracked files have changes.

    Untracked files and the benchmark records (``RECORD_PATHS``: results the scripts write while a sweep
    runs, between its runs) do not count. Returns ``unknown`` outside a git checkout.
    """

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        excluded = [f":(exclude){path}" for path in RECORD_PATHS]
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", *excluded))
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit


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
