"""Multi-process runs (``trainer=ddp``, ``trainer=ddp_cpu``) under the ``dmm-align`` command and Hydra.

Lightning's DDP launcher starts ranks 1..W-1 by re-running the script with ``sys.argv[1:]`` plus
``hydra.run.dir=<HydraConfig run.dir>``. Under ``dmm-align`` that is wrong in three ways: ``sys.argv[0]`` is
``"dmm-align train"`` (not a file), the sub-command is not in ``sys.argv[1:]``, and in a multirun
``run.dir`` is not the job's folder (and ``sys.argv`` holds the whole sweep). So:

- :func:`child_command` makes the launcher re-run exactly this job (``dmm-align <task> <the job's
  overrides>``) into this job's folder, so every rank writes one run folder;
- in a multirun (:func:`needs_own_process`), a multi-process row runs as its own ``dmm-align`` process
  (:func:`run_job_in_subprocess`): each row then gets a fresh process group and environment (the launcher
  leaves ``LOCAL_RANK`` / ``WORLD_SIZE`` and an initialized process group behind in the process that ran it),
  and one run folder, the row's.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L

__all__ = ["launches_processes", "hydra_job", "in_multirun", "needs_own_process", "child_command", "run_job_in_subprocess"]

log = logging.getLogger(__name__)


def launches_processes(trainer: L.Trainer) -> bool:
    """Whether ``trainer`` will start processes of its own (multi-process, not started by torchrun / SLURM)."""
    environment = getattr(trainer.strategy, "cluster_environment", None)
    if trainer.world_size <= 1 or environment is None:
        return False
    return not environment.creates_processes_externally


def hydra_job() -> Any | None:
    """The running Hydra job's ``hydra`` node, None outside a Hydra app (tests, notebooks)."""
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def in_multirun() -> bool:
    """Whether this runs as a job of a Hydra multirun (``-m``)."""
    from hydra.types import RunMode

    job = hydra_job()
    return job is not None and job.mode == RunMode.MULTIRUN


def needs_own_process(trainer: L.Trainer) -> bool:
    """A multirun row whose trainer starts processes: it must run as its own ``dmm-align`` process."""
    return in_multirun() and launches_processes(trainer)


def _command_prefix(task: str) -> list[str]:
    """How to start ``dmm-align <task>`` again: the console script (or ``-m <module>``) that runs now."""
    import __main__

    spec = getattr(__main__, "__spec__", None)
    if spec is not None:
        return [sys.executable, "-m", spec.name, task]
    script = getattr(__main__, "__file__", None)
    if script is None:
        raise RuntimeError("cannot tell how to start dmm-align again (no __main__ file)")
    return [sys.executable, str(Path(script).resolve()), task]


def _job_overrides() -> list[str]:
    job = hydra_job()
    return [] if job is None else list(job.overrides.task)


@contextmanager
def child_command(task: str, trainer: L.Trainer) -> Iterator[None]:
    """While active, Lightning's launcher starts the other ranks as ``dmm-align <task> <this job's
    overrides> hydra.run.dir=<this job's folder>``.

    Raises:
        RuntimeError: the trainer starts processes but this is no Hydra app (an in-process ``train()`` /
            ``evaluate()`` call): the launcher would re-run the calling program.
    """
    if not launches_processes(trainer):
        yield
        return
    job = hydra_job()
    if job is None:
        raise RuntimeError(
            f"trainer with {trainer.world_size} processes: its launcher starts the other ranks by re-running the "
            "command, so run it as `dmm-align train|eval trainer=ddp_cpu ...`, not in-process"
        )
    from omegaconf import open_dict, read_write

    saved_argv, saved_dir = list(sys.argv), job.run.dir
    prefix = _command_prefix(task)
    # the launcher runs [python, -m, <module>] + argv[1:], or [python, <argv[0] made absolute>] + argv[1:]
    script = saved_argv[0] if prefix[1] == "-m" else prefix[1]
    sys.argv = [script, task, *_job_overrides()]
    with read_write(job), open_dict(job):
        job.run.dir = job.runtime.output_dir
    try:
        yield
    finally:
        sys.argv = saved_argv
        with read_write(job), open_dict(job):
            job.run.dir = saved_dir


def run_job_in_subprocess(task: str, run_dir: Path) -> int:
    """Runs this Hydra job's overrides as its own ``dmm-align <task>`` process writing into ``run_dir``.

    Returns:
        The process's exit code.
    """
    command = [*_command_prefix(task), *_job_overrides(), f"hydra.run.dir={run_dir}", "hydra.output_subdir=null"]
    log.info("multi-process row: running it as its own process: %s", " ".join(command))
    return subprocess.run(command, check=False).returncode
