"""``train`` and ``evaluate``: build everything from a composed config and run it.

Both write into the run folder (``paths.run_dir``): ``config.yaml``, ``metrics.json`` / ``metrics.md``
(the test split), and when training ``metrics_val.json`` (the last validation) and
``checkpoints/last.ckpt``, plus the logger's files.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from dmm_align.checkpoints import CONFIG_KEY, checkpoint_version, migrate_config, migrate_state_dict, read_checkpoint
from dmm_align.metrics.callback import RegistrationMetricsCallback
from dmm_align.metrics.report import write_metrics_json
from dmm_align.models.module import RegistrationModule

__all__ = ["train", "evaluate", "build_model", "load_model_from_checkpoint"]

log = logging.getLogger(__name__)


@contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Silences Lightning notes that do not apply here: batches are typed objects moved by the module's own
    hook; lightning 2.6 calls a torch pytree API that torch 2.13 deprecates; a run resumed from a mid-epoch
    checkpoint restarts that epoch's shuffled order, which is harmless for i.i.d. pairs."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
        warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended before the epoch ended.*")
        yield


def _run_dir(cfg: DictConfig) -> Path:
    path = Path(cfg.paths.run_dir)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _save_config(cfg: DictConfig, run_dir: Path) -> None:
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))


def build_model(cfg: DictConfig) -> RegistrationModule:
    """Instantiates the model preset and stores the resolved run config in it (for checkpoints)."""
    model = instantiate(cfg.model, _convert_="partial")
    model.run_config = OmegaConf.to_container(cfg, resolve=True)
    return model


FINE_CHANCE_FORMULATION = "dmm_align.models.matching.formulations.RandomAssignment"


def load_model_from_checkpoint(path: str | Path, fine_chance_seed: int | None = None) -> RegistrationModule:
    """Rebuilds a model from a checkpoint alone: its stored config (migrated to the current layout), then
    its weights. The file is read with :func:`dmm_align.checkpoints.read_checkpoint` (no code runs).

    Args:
        path: the checkpoint.
        fine_chance_seed: when set, the model is built with the fine formulation replaced by a random point
            of the patch per pixel (``RandomAssignment`` with this seed) and loads every weight but the
            formulation's: chance on this checkpoint's own coarse stage.
    """
    path = Path(path)
    checkpoint = read_checkpoint(path)
    if CONFIG_KEY not in checkpoint:
        raise KeyError(f"{path}: checkpoint carries no dmm-align config (key {CONFIG_KEY!r}); was it written by dmm-align?")
    if "state_dict" not in checkpoint:
        raise KeyError(f"{path}: checkpoint carries no weights (key 'state_dict')")
    version = checkpoint_version(checkpoint)
    config = migrate_config(checkpoint[CONFIG_KEY], version)
    state_dict = migrate_state_dict(checkpoint["state_dict"], version)
    if fine_chance_seed is not None:
        config, state_dict = _with_fine_chance(config, state_dict, fine_chance_seed, path)
    model = instantiate(OmegaConf.create(config).model, _convert_="partial")
    _load_weights(model, state_dict, path)
    model.run_config = config
    return model


def _with_fine_chance(
    config: dict[str, Any], state_dict: dict[str, torch.Tensor], seed: int, path: Path
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The config with a random fine formulation, and the weights without the learned formulation's."""
    fine = config["model"].get("fine") or {}
    if "formulation" not in fine:
        raise TypeError(f"{path}: fine_chance needs a model with a fine stage (model.fine.formulation)")
    config = {**config, "model": {**config["model"], "fine": {
        **fine, "formulation": {"_target_": FINE_CHANCE_FORMULATION, "seed": seed},
    }}}
    kept = {key: value for key, value in state_dict.items() if not key.startswith("fine.formulation.")}
    return config, kept


def _load_weights(model: RegistrationModule, state_dict: dict[str, torch.Tensor], path: Path) -> None:
    """Loads ``state_dict`` into ``model``; a key mismatch names the checkpoint and the keys."""
    result = model.load_state_dict(state_dict, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise KeyError(
            f"{path}: checkpoint weights do not fit the model its config builds "
            f"(missing {sorted(result.missing_keys)}, unexpected {sorted(result.unexpected_keys)}); "
            "it was written by a version of dmm-align whose modules had other parameters"
        )


def _loggers(cfg: DictConfig) -> list[Any]:
    if not cfg.get("logger"):
        return []
    return [instantiate(conf) for conf in cfg.logger.values() if conf is not None and "_target_" in conf]


def _callbacks(cfg: DictConfig, training: bool) -> list[L.Callback]:
    callbacks = []
    for name, conf in (cfg.get("callbacks") or {}).items():
        if conf is None or "_target_" not in conf:
            continue
        if name == "checkpoint" and not training:
            continue
        callbacks.append(instantiate(conf))
    return callbacks


def _metrics_callback(callbacks: list[L.Callback]) -> RegistrationMetricsCallback:
    for callback in callbacks:
        if isinstance(callback, RegistrationMetricsCallback):
            return callback
    raise KeyError("callbacks.metrics (RegistrationMetricsCallback) is required to evaluate")


def _trainer(cfg: DictConfig, callbacks: list[L.Callback], loggers: list[Any], run_dir: Path) -> L.Trainer:
    return instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False, default_root_dir=str(run_dir), _convert_="partial"
    )


def _finish_loggers(loggers: list[Any]) -> None:
    for logger in loggers:
        experiment_finish = getattr(getattr(logger, "_experiment", None), "finish", None)
        if experiment_finish is not None:
            experiment_finish()


def _set_test_iterations(model: RegistrationModule, iterations: int | None) -> None:
    """Gives the model a pose solver with the protocol's test iterations (a new solver, not an edited one)."""
    with_iterations = getattr(model.pose_solver, "with_iterations", None)
    if iterations is not None and with_iterations is not None:
        model.pose_solver = with_iterations(int(iterations))


def train(cfg: DictConfig) -> dict[str, Any]:
    """Fits the model, resuming from ``ckpt_path`` or the run folder's ``last.ckpt``, then tests it.

    Returns:
        The test summary (or the last validation summary when ``test_after_fit`` is false).
    """
    L.seed_everything(cfg.seed, workers=True)
    run_dir = _run_dir(cfg)
    _save_config(cfg, run_dir)
    datamodule = instantiate(cfg.data, _convert_="partial")
    model = build_model(cfg)
    if not model.is_trainable:
        raise ValueError(f"model {model.preset_name!r} has no trainable parameters; evaluate it with `dmm-align eval`")
    callbacks = _callbacks(cfg, training=True)
    metrics = _metrics_callback(callbacks)
    loggers = _loggers(cfg)
    resume = cfg.get("ckpt_path")
    last = run_dir / "checkpoints" / "last.ckpt"
    if resume is None and last.is_file():
        resume = str(last)
        log.info("resuming from %s", last)
    try:
        with _quiet_lightning():
            trainer = _trainer(cfg, callbacks, loggers, run_dir)
            trainer.fit(model, datamodule=datamodule, ckpt_path=resume)
            if model.last_validated_step != trainer.global_step:
                # a run that stops on max_steps mid-epoch has not validated its final weights yet
                trainer.validate(model, datamodule=datamodule, verbose=False)
            if "val" in metrics.summaries:
                write_metrics_json(run_dir / "metrics_val.json", metrics.summaries["val"], split="val")
            if not cfg.get("test_after_fit", True):
                return metrics.summaries.get("val", {})
            _set_test_iterations(model, cfg.get("test_ransac_iterations"))
            trainer.test(model, datamodule=datamodule, verbose=False)
            return metrics.summaries["test"]
    finally:
        _finish_loggers(loggers)


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Tests a preset or a checkpoint on ``cfg.split``: metrics.json (test) or metrics_val.json (val) in the run folder.

    ``fine_chance: true`` builds the model with its fine formulation replaced by a random point of the
    patch per pixel (:func:`load_model_from_checkpoint`): chance on the model's own coarse stage.
    """
    L.seed_everything(cfg.seed, workers=True)
    run_dir = _run_dir(cfg)
    _save_config(cfg, run_dir)
    datamodule = instantiate(cfg.data, _convert_="partial")
    fine_chance_seed = int(cfg.seed) if cfg.get("fine_chance") else None
    if cfg.get("ckpt_path"):
        model = load_model_from_checkpoint(cfg.ckpt_path, fine_chance_seed)
    elif fine_chance_seed is not None:
        raise ValueError("fine_chance=true evaluates a trained checkpoint: set ckpt_path")
    else:
        model = build_model(cfg)
    _set_test_iterations(model, cfg.get("test_ransac_iterations"))
    callbacks = _callbacks(cfg, training=False)
    metrics = _metrics_callback(callbacks)
    loggers = _loggers(cfg)
    try:
        with _quiet_lightning():
            trainer = _trainer(cfg, callbacks, loggers, run_dir)
            split = cfg.get("split", "test")
            if split == "test":
                trainer.test(model, datamodule=datamodule, verbose=False)
                return metrics.summaries["test"]
            if split == "val":
                trainer.validate(model, datamodule=datamodule, verbose=False)
                write_metrics_json(run_dir / "metrics_val.json", metrics.summaries["val"], split="val")
                return metrics.summaries["val"]
            raise ValueError(f"split must be 'test' or 'val', got {split!r}")
    finally:
        _finish_loggers(loggers)
