"""The Hydra entry points behind ``dmm-align train`` and ``dmm-align eval``."""

from __future__ import annotations

import logging
import os
import sys

import hydra
from omegaconf import DictConfig

from dmm_align.config import register_schemas, searchpath_override
from dmm_align.paths import CONF_DIR

__all__ = ["hydra_entry"]

log = logging.getLogger("dmm_align")


def _print_summary(summary: dict) -> None:
    from dmm_align.metrics.report import rich_table

    from rich.console import Console

    Console().print(rich_table(summary))


def _run(task: str, cfg: DictConfig) -> float | None:
    from dmm_align.checkpoints import CheckpointError
    from dmm_align.data.errors import DataError
    from dmm_align.tasks import evaluate, train

    if cfg.get("retain_freed_memory", False):
        from dmm_align.host_memory import retain_freed_memory

        retain_freed_memory()
    try:
        summary = train(cfg) if task == "train" else evaluate(cfg)
    except (DataError, CheckpointError) as error:  # bad input: one message naming the file, no traceback
        log.error("%s", error)
        sys.exit(2)
    # under DDP every process returns the summary; one table is printed, by rank 0
    if summary and int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", "0"))) == 0:
        _print_summary(summary)
        log.info("run folder: %s", cfg.paths.run_dir)
        rr = summary.get("overall", {}).get("RR")
        return None if rr is None else float(rr)
    return None


def hydra_entry(task: str) -> None:
    """Runs ``task`` ("train" or "eval") under Hydra with the remaining command-line arguments."""
    register_schemas()
    sys.argv.append(searchpath_override())

    @hydra.main(config_path=str(CONF_DIR), config_name=task if task == "train" else "eval", version_base="1.3")
    def _main(cfg: DictConfig) -> float | None:
        return _run(task, cfg)

    _main()
