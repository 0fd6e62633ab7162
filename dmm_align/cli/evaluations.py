"""``dmm-align`` child processes (evaluations, training runs), several at a time, the cores shared out between
them."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["EVAL_LOG", "child_command", "eval_command", "run_children", "run_evaluations"]

EVAL_LOG = "eval.log"
"""Where each evaluation's output goes, in its run folder."""


def child_command(task: str, overrides: list[str]) -> list[str]:
    """``dmm-align TASK OVERRIDES`` as its own process (Hydra owns a process's config state)."""
    return [sys.executable, "-m", "dmm_align.cli.main", task, *overrides]


def eval_command(overrides: list[str]) -> list[str]:
    """``dmm-align eval OVERRIDES`` as its own process."""
    return child_command("eval", overrides)


def run_children(task: str, jobs: dict[Path, list[str]], at_once: int, log_name: str,
                 progress: bool = False) -> list[Path]:
    """Runs ``dmm-align TASK OVERRIDES`` per run folder, ``at_once`` at a time, each with ``OMP_NUM_THREADS``
    its share of the cores (the cores over ``min(at_once, len(jobs))``) and its output in FOLDER/LOG_NAME.

    Args:
        task: the ``dmm-align`` command (``eval``, ``train``).
        jobs: run folder -> the command's overrides (``hydra.run.dir`` among them).
        at_once: commands running together (>= 1).
        log_name: the file in each run folder that takes the command's output.
        progress: print a line per finished command.

    Returns:
        The run folders whose command failed (the others ran to the end).
    """
    if at_once < 1:
        raise ValueError(f"at_once must be >= 1, got {at_once}")
    env = {**os.environ, "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // min(at_once, max(len(jobs), 1))))}
    queue, running, failed, done = list(jobs.items()), [], [], 0
    while queue or running:
        while queue and len(running) < at_once:
            folder, overrides = queue.pop(0)
            folder.mkdir(parents=True, exist_ok=True)
            with (folder / log_name).open("w") as log:
                running.append((folder, subprocess.Popen(child_command(task, overrides), env=env, stdout=log,
                                                         stderr=subprocess.STDOUT)))
        time.sleep(0.2)
        for folder, process in list(running):
            if process.poll() is None:
                continue
            running.remove((folder, process))
            done += 1
            if process.returncode != 0:
                failed.append(folder)
            if progress:
                state = "failed" if process.returncode != 0 else "done"
                print(f"[{done}/{len(jobs)}] {folder}: {state}", flush=True)
    return failed


def run_evaluations(jobs: dict[Path, list[str]], at_once: int, progress: bool = False) -> list[Path]:
    """Runs ``dmm-align eval OVERRIDES`` per run folder (:func:`run_children`, output in FOLDER/eval.log).

    An evaluation at batch size 1 (one pair's forward pass, then its RANSAC) keeps few cores busy, so two of
    them side by side take about as long as the slower one alone.

    Returns:
        The run folders whose evaluation failed (the others ran to the end).
    """
    return run_children("eval", jobs, at_once, EVAL_LOG, progress)
