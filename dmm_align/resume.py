"""What a killed training run needs to continue exactly where its last checkpoint left it.

- :class:`AtomicCheckpointIO`: checkpoints are written to a temporary file in the same folder and moved over
  the previous one with ``os.replace``, so a kill during a save leaves the previous checkpoint loadable.
- :class:`RandomStateCallback`: every process's RNG states (torch CPU and CUDA, NumPy, Python) go into the
  checkpoint; a resumed run restores its own when training starts. (Lightning restores the weights, the
  optimizer, the schedulers, the loops' counters and, through
  :class:`~dmm_align.data.samplers.ResumableDataLoader`, the data order.)
- :func:`continued_loggers`: a resumed run logs into the run it continues: the CSV logger's version (its rows
  from before the resume point kept, the rest written again), the offline wandb run's id.
- :func:`finished_run`: the stored test metrics of a run folder whose training is complete, which
  ``dmm-align train`` does not train again.

All states are tensors and plain values: a checkpoint stays readable with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import csv
import logging
import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.fabric.utilities.types import _PATH
from lightning.pytorch.loggers import CSVLogger, WandbLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig

__all__ = [
    "AtomicCheckpointIO",
    "RandomStateCallback",
    "ContinuedCSVLogger",
    "continued_loggers",
    "training_complete",
    "finished_run",
]

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------------------
# atomic checkpoints


class AtomicCheckpointIO(TorchCheckpointIO):
    """Saves a checkpoint to ``.<name>.tmp`` next to it, flushes it to disk, then ``os.replace``-s it over
    ``<name>``: readers (and a resumed run) see the previous complete file or the new complete file, never a
    partial one. Remote (fsspec) paths fall back to Lightning's own save."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(
                "`Trainer.save_checkpoint(..., storage_options=...)` with `storage_options` arg"
                f" is not supported for `{type(self).__name__}`."
            )
        text = str(path)
        if "://" in text:
            if not text.startswith("file://"):
                super().save_checkpoint(checkpoint, path)
                return
            text = text[len("file://"):]
        path = Path(text)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            with open(tmp, "wb") as handle:
                torch.save(checkpoint, handle)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        try:  # make the rename itself durable
            directory = os.open(path.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(directory)
        except OSError:
            pass
        finally:
            os.close(directory)


# ----------------------------------------------------------------------------------------------------------
# RNG states


def _rng_state() -> dict[str, Any]:
    """This process's RNG states as tensors and plain values."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "internal": [int(v) for v in internal], "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state(("MT19937", numpy["keys"].numpy().astype(np.uint32), numpy["pos"], numpy["has_gauss"],
                         numpy["cached_gaussian"]))
    python = state["python"]
    random.setstate((python["version"], tuple(python["internal"]), python["gauss"]))
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        else:
            log.warning("checkpoint holds CUDA RNG states of %d devices, this process sees %d: not restored",
                        len(cuda), torch.cuda.device_count())


class RandomStateCallback(L.Callback):
    """Checkpoints every process's RNG states; a resumed run restores its process's states at train start.

    Under ``torch.distributed`` the states of all ranks are gathered into the checkpoint (rank ``r`` restores
    entry ``r``). A resumed run that has not trained yet when it saves (its budget was already reached)
    saves the states it restored, so the chain of states stays the uninterrupted run's.
    """

    def __init__(self) -> None:
        super().__init__()
        self._loaded: list[dict[str, Any]] | None = None
        self._restored: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        local = self._restored if self._restored is not None else _rng_state()
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            states: list[Any] = [None] * dist.get_world_size()
            dist.all_gather_object(states, local)
        else:
            states = [local]
        return {"world_size": len(states), "states": states}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._loaded = list(state_dict.get("states") or [])

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not self._loaded:
            return
        rank = trainer.global_rank
        if len(self._loaded) != trainer.world_size:
            log.warning("checkpoint holds RNG states of %d processes, this run has %d: rank %d restores entry %d",
                        len(self._loaded), trainer.world_size, rank, rank % len(self._loaded))
        state = self._loaded[rank % len(self._loaded)]
        _set_rng_state(state)
        self._restored, self._loaded = state, None

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        self._restored = None  # from here on the live states are the run's


# ----------------------------------------------------------------------------------------------------------
# loggers


class _ContinuedWriter(ExperimentWriter):
    """A CSV writer that continues an existing ``metrics.csv`` instead of deleting it: on its first save it
    rewrites the file (atomically) with the previous rows of steps before the first step this run logs (the
    rows after the checkpoint, which this run logs again, are dropped, and so are rows cut off by a kill),
    then appends as usual."""

    def __init__(self, log_dir: str) -> None:
        self._previous: list[dict[str, str]] | None = []
        self._previous_keys: list[str] = []
        super().__init__(log_dir)

    def _check_log_dir_exists(self) -> None:
        path = Path(self.metrics_file_path)
        if not path.is_file():
            return
        with open(path, newline="") as handle:
            reader = csv.DictReader(handle)
            self._previous_keys = [key for key in (reader.fieldnames or []) if key]
            self._previous = [row for row in reader if None not in row and None not in row.values()]

    def save(self) -> None:
        if self._previous is None or not self.metrics:
            super().save()
            return
        steps = [int(m["step"]) for m in self.metrics if "step" in m]
        first = min(steps) if steps else None
        kept = [
            {key: value for key, value in row.items() if value != ""}
            for row in self._previous
            if first is None or (row.get("step") not in (None, "") and int(float(row["step"])) < first)
        ]
        self._record_new_keys()
        self.metrics_keys = sorted(set(self.metrics_keys) | set(self._previous_keys))
        path = Path(self.metrics_file_path)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=self.metrics_keys)
            writer.writeheader()
            writer.writerows(kept)
            writer.writerows(self.metrics)
        os.replace(tmp, path)
        self.metrics = []
        self._previous = None


class ContinuedCSVLogger(CSVLogger):
    """A :class:`~lightning.pytorch.loggers.CSVLogger` that continues an existing version's ``metrics.csv``."""

    @property
    @rank_zero_experiment
    def experiment(self) -> ExperimentWriter:
        if self._experiment is not None:
            return self._experiment
        self._fs.makedirs(self.root_dir, exist_ok=True)
        self._experiment = _ContinuedWriter(log_dir=self.log_dir)
        return self._experiment


def _latest_csv_version(root: Path) -> int | None:
    versions = []
    for child in root.glob("version_*"):
        suffix = child.name.removeprefix("version_")
        if child.is_dir() and suffix.isdigit():
            versions.append(int(suffix))
    return max(versions) if versions else None


def _wandb_run_id(save_dir: Path) -> str | None:
    """The id of the newest (offline or online) wandb run under ``save_dir/wandb``."""
    runs = [p for p in (save_dir / "wandb").glob("*run-*-*") if p.is_dir()]
    if not runs:
        return None
    newest = max(runs, key=lambda p: p.name.split("-")[-2] if p.name.count("-") >= 2 else "")
    return newest.name.rsplit("-", 1)[-1]


def continued_loggers(configs: Mapping[str, Any], instantiate: Any) -> list[Any]:
    """Instantiates the ``logger`` configs for a resumed run: a CSV logger continues its latest version, a
    wandb logger its latest run id (``resume="allow"``); other loggers as configured."""
    loggers = []
    for conf in configs.values():
        if conf is None or "_target_" not in conf:
            continue
        logger = instantiate(conf)
        if isinstance(logger, CSVLogger) and not isinstance(logger, ContinuedCSVLogger):
            version = _latest_csv_version(Path(logger.root_dir))
            if version is not None:
                logger = ContinuedCSVLogger(
                    save_dir=logger.save_dir, name=logger.name, version=version, prefix=logger._prefix,
                    flush_logs_every_n_steps=logger._flush_logs_every_n_steps,
                )
        elif isinstance(logger, WandbLogger) and not logger._wandb_init.get("id"):
            run_id = _wandb_run_id(Path(logger.save_dir or "."))
            if run_id is not None:
                logger = instantiate(conf, id=run_id, resume="allow")
        loggers.append(logger)
    return loggers


# ----------------------------------------------------------------------------------------------------------
# finished runs


def training_complete(checkpoint: Mapping[str, Any], trainer_cfg: DictConfig | Mapping[str, Any]) -> bool:
    """Whether ``checkpoint`` has reached the training budget of ``trainer_cfg`` (max_steps, else
    max_epochs; a time budget counts as reached)."""
    max_steps = int(trainer_cfg.get("max_steps", -1) or -1)
    if max_steps > 0:
        return int(checkpoint.get("global_step", 0)) >= max_steps
    if trainer_cfg.get("max_time"):
        return True
    max_epochs = trainer_cfg.get("max_epochs")
    max_epochs = 1000 if max_epochs is None else int(max_epochs)  # Lightning's default without max_steps
    if max_epochs < 0:
        return False
    try:
        completed = checkpoint["loops"]["fit_loop"]["epoch_progress"]["current"]["completed"]
    except (KeyError, TypeError):
        completed = int(checkpoint.get("epoch", 0))
    return int(completed) >= max_epochs


def finished_run(cfg: DictConfig, run_dir: Path, checkpoint_path: Path) -> dict[str, Any] | None:
    """The test metrics (``metrics.json``) of a run folder whose training is complete, else None.

    Complete: ``metrics.json`` exists (it is written after training and testing) and the folder's checkpoint
    is at the configured budget, or the folder has no checkpoint (nothing to continue from: training again
    would overwrite the finished results). A run whose budget was raised since continues.
    """
    from dmm_align.checkpoints import read_checkpoint
    from dmm_align.metrics.report import read_metrics_json

    metrics = run_dir / "metrics.json"
    if not metrics.is_file():
        return None
    if checkpoint_path.is_file():
        try:
            checkpoint = read_checkpoint(checkpoint_path)
        except ValueError as error:
            log.warning("%s; treating the run as finished since metrics.json exists", error)
        else:
            if not training_complete(checkpoint, cfg.trainer):
                return None
    return read_metrics_json(metrics)
