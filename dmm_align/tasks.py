"""``train`` and ``evaluate``: build everything from a composed config and run it.

Both write into the run folder (``paths.run_dir``): ``config.yaml``, ``metrics.json`` / ``metrics.md`` and
``pairs.jsonl`` (the test split, by :class:`RegistrationMetricsCallback`), and when training
``metrics_val.json`` (the last validation; no pairs file) and ``checkpoints/last.ckpt``, plus the logger's
files.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint, ProgressBar
from lightning.pytorch.utilities.rank_zero import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from dmm_align.checkpoints import CONFIG_KEY, CheckpointError, checkpoint_version, migrate_config, migrate_state_dict, read_checkpoint
from dmm_align.data.index import write_json_atomic
from dmm_align.distributed import child_command, in_multirun, needs_own_process, run_job_in_subprocess
from dmm_align.metrics.callback import RegistrationMetricsCallback
from dmm_align.metrics.report import read_metrics_json, write_metrics_json
from dmm_align.models.module import RegistrationModule
from dmm_align.resume import AtomicCheckpointIO, RandomStateCallback, continued_loggers, finished_run

__all__ = ["train", "evaluate", "build_model", "load_model_from_checkpoint", "fit_seconds", "TIMING_FILE"]

log = logging.getLogger(__name__)


@contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Silences Lightning notes that do not apply here: batches are typed objects moved by the module's own
    hook; lightning 2.6 calls a torch pytree API that torch 2.13 deprecates; a resumed mid-epoch run's
    training loader is resumable (it skips the batches already trained on), which Lightning cannot see when
    a checkpoint of an older version carries no loader state."""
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


def load_model_from_checkpoint(
    path: str | Path, fine_chance_seed: int | None = None, model_override: Mapping[str, Any] | None = None
) -> RegistrationModule:
    """Rebuilds a model from a checkpoint alone: its stored config (migrated to the current layout), then
    its weights, in eval mode. The file is read with :func:`dmm_align.checkpoints.read_checkpoint` (no code
    runs).

    Args:
        path: the checkpoint.
        fine_chance_seed: when set, the model is built with the fine formulation replaced by a random point
            of the patch per pixel (``RandomAssignment`` with this seed) and loads every weight but the
            formulation's: chance on this checkpoint's own coarse stage.
        model_override: keys of the stored model config to change before building it (nested, as
            ``{"loop": {"iterations": 0}}``): inference settings such as the loop's rounds or the
            refinement's start timestep. Every key must exist in the stored config, and the weights must
            still fit the model it builds.
    """
    path = Path(path)
    checkpoint = read_checkpoint(path)
    if CONFIG_KEY not in checkpoint:
        raise CheckpointError(f"{path}: checkpoint carries no dmm-align config (key {CONFIG_KEY!r}); was it written by dmm-align?")
    if "state_dict" not in checkpoint:
        raise CheckpointError(f"{path}: checkpoint carries no weights (key 'state_dict')")
    version = checkpoint_version(checkpoint)
    try:
        config = migrate_config(checkpoint[CONFIG_KEY], version)
    except CheckpointError as error:
        raise CheckpointError(f"{path}: {error}") from None
    state_dict = migrate_state_dict(checkpoint["state_dict"], version)
    if fine_chance_seed is not None:
        config, state_dict = _with_fine_chance(config, state_dict, fine_chance_seed, path)
    if model_override:
        config = _with_model_override(config, model_override, path)
    try:
        model = instantiate(OmegaConf.create(config).model, _convert_="partial")
    except Exception as error:  # a config of another version or of a foreign project: say which file
        raise CheckpointError(f"{path}: the stored model config does not build here: {error}") from error
    _load_weights(model, state_dict, path)
    model.run_config = config
    model.trained_steps = int(checkpoint.get("global_step", 0))
    return model.eval()


_MISSING = object()


def _with_model_override(config: dict[str, Any], override: Mapping[str, Any], path: Path) -> dict[str, Any]:
    """The stored config with ``override`` merged into its model; a key the stored model config lacks is an
    error naming it (a typo would otherwise evaluate the unchanged model)."""
    stored = OmegaConf.create(config)
    for key in _leaf_keys(override):
        if OmegaConf.select(stored.model, key, default=_MISSING) is _MISSING:
            raise CheckpointError(f"{path}: model_override.{key}: the checkpoint's model config has no key {key!r}")
    model = OmegaConf.merge(stored.model, OmegaConf.create(dict(override)))
    stored.model = model
    return OmegaConf.to_container(stored, resolve=False)  # type: ignore[return-value]


def _leaf_keys(tree: Mapping[str, Any], prefix: str = "") -> list[str]:
    """The dotted keys of a nested mapping's leaves: ``{"a": {"b": 1}}`` -> ``["a.b"]``."""
    keys: list[str] = []
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            keys.extend(_leaf_keys(value, dotted + "."))
        else:
            keys.append(dotted)
    return keys


def initialize_from_checkpoint(model: RegistrationModule, path: str | Path) -> list[str]:
    """Loads a trained checkpoint's weights into a freshly built model: the start of a fine-tuning run (the
    optimizer, schedulers and step counter start anew; the file is read without running code).

    A stage whose class is the checkpoint's must take its weights whole; a stage of another class (a hinge
    added to a trained matcher, say) keeps its initialization and the checkpoint's weights of it are left
    out.

    Returns:
        The names of the stages left at their initialization.

    Raises:
        CheckpointError: naming the file, when it is no dmm-align checkpoint or a stage's weights do not fit.
    """
    path = Path(path)
    if model.run_config is None:
        raise ValueError("initialize_from_checkpoint compares the model's stages with the checkpoint's: build the "
                         "model with build_model (it stores the run config)")
    checkpoint = read_checkpoint(path)
    if CONFIG_KEY not in checkpoint or "state_dict" not in checkpoint:
        raise CheckpointError(f"{path}: init_weights needs a dmm-align checkpoint (a config and weights)")
    version = checkpoint_version(checkpoint)
    stored = migrate_config(checkpoint[CONFIG_KEY], version)["model"]
    current = (model.run_config or {}).get("model", {})
    fresh = [
        name for name, _ in model.named_children()
        if _stage_target(current.get(name)) != _stage_target(stored.get(name))
    ]
    state_dict = {
        key: value for key, value in migrate_state_dict(checkpoint["state_dict"], version).items()
        if key.split(".", 1)[0] not in fresh
    }
    try:
        result = model.load_state_dict(state_dict, strict=False)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: init_weights: the checkpoint's weights do not fit this model: {error}") from None
    missing = [key for key in result.missing_keys if key.split(".", 1)[0] not in fresh]
    if missing or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: init_weights: the checkpoint's weights do not fit this model's stages of the same class "
            f"(missing {sorted(missing)}, unexpected {sorted(result.unexpected_keys)})"
        )
    model.initialized_from = str(path)
    return fresh


def _stage_target(config: Any) -> Any:
    """A stage config's ``_target_`` (its class), None without one."""
    return config.get("_target_") if isinstance(config, dict) else None


def _with_fine_chance(
    config: dict[str, Any], state_dict: dict[str, torch.Tensor], seed: int, path: Path
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """The config with a random fine formulation, and the weights without the learned formulation's."""
    fine = config["model"].get("fine") or {}
    if "formulation" not in fine:
        raise CheckpointError(f"{path}: fine_chance needs a model with a fine stage (model.fine.formulation)")
    config = {**config, "model": {**config["model"], "fine": {
        **fine, "formulation": {"_target_": FINE_CHANCE_FORMULATION, "seed": seed},
    }}}
    kept = {key: value for key, value in state_dict.items() if not key.startswith("fine.formulation.")}
    return config, kept


def _load_weights(model: RegistrationModule, state_dict: dict[str, torch.Tensor], path: Path) -> None:
    """Loads ``state_dict`` into ``model``; a key or shape mismatch names the checkpoint and the keys."""
    try:
        result = model.load_state_dict(state_dict, strict=False)
    except RuntimeError as error:  # shapes that do not fit (torch names the tensors, not the file)
        raise CheckpointError(f"{path}: checkpoint weights do not fit the model its config builds: {error}") from None
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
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
    progress_bar = bool(OmegaConf.select(cfg, "trainer.enable_progress_bar", default=True))
    for name, conf in (cfg.get("callbacks") or {}).items():
        if conf is None or "_target_" not in conf:
            continue
        callback = instantiate(conf)
        if isinstance(callback, ModelCheckpoint) and not training:
            continue  # checkpoint and milestones: an evaluation writes no checkpoint
        if isinstance(callback, ProgressBar) and not progress_bar:
            continue  # Lightning refuses a progress bar callback when the bar is off
        callbacks.append(callback)
    return callbacks


def _metrics_callback(callbacks: list[L.Callback]) -> RegistrationMetricsCallback:
    for callback in callbacks:
        if isinstance(callback, RegistrationMetricsCallback):
            return callback
    raise KeyError("callbacks.metrics (RegistrationMetricsCallback) is required to evaluate")


def _trainer(
    cfg: DictConfig, callbacks: list[L.Callback], loggers: list[Any], run_dir: Path, plugins: list[Any] | None = None
) -> L.Trainer:
    extra = {} if plugins is None else {"plugins": plugins}
    return instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False, default_root_dir=str(run_dir), _convert_="partial",
        **extra,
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


def _is_rank_zero() -> bool:
    """Rank 0, also before the trainer exists (Lightning reads the rank from the launcher's environment)."""
    return rank_zero_only.rank == 0


def _training_callbacks(cfg: DictConfig) -> list[L.Callback]:
    """The configured callbacks plus the RNG-state checkpointing a resumed run needs."""
    callbacks = _callbacks(cfg, training=True)
    if not any(isinstance(callback, RandomStateCallback) for callback in callbacks):
        callbacks.append(RandomStateCallback())
    return callbacks


def _training_loggers(cfg: DictConfig, resuming: bool) -> list[Any]:
    """The configured loggers; a resumed run's continue the run they logged before (:mod:`dmm_align.resume`)."""
    if not cfg.get("logger"):
        return []
    if not resuming:
        return _loggers(cfg)
    return continued_loggers(cfg.logger, instantiate)


def _save_final_checkpoint(trainer: L.Trainer) -> None:
    """Saves ``last.ckpt`` at the final step when the periodic checkpoints stopped short of it (a budget that
    is no multiple of ``every_n_train_steps``), so the folder's checkpoint is the trained (and tested) model
    and a re-run of the finished run trains nothing."""
    callback = trainer.checkpoint_callback
    if not isinstance(callback, ModelCheckpoint) or not callback.save_last or callback.dirpath is None:
        return
    if getattr(callback, "_last_global_step_saved", -1) == trainer.global_step:
        return
    path = callback.format_checkpoint_name({}, callback.CHECKPOINT_NAME_LAST)
    callback.last_model_path = path
    trainer.save_checkpoint(path)


def _row_in_own_process(cfg: DictConfig, task: str, run_dir: Path) -> dict[str, Any] | None:
    """In a Hydra multirun, a row whose trainer starts several processes runs as its own ``dmm-align``
    process (:mod:`dmm_align.distributed`); returns its summary, None when the row runs here."""
    if not in_multirun():
        return None
    probe = instantiate(cfg.trainer, logger=False, callbacks=[], enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, default_root_dir=str(run_dir))
    if not needs_own_process(probe):
        return None
    code = run_job_in_subprocess(task, run_dir)
    if code != 0:
        raise RuntimeError(f"the multi-process row in {run_dir} failed (exit code {code}); see its log there")
    for name in ("metrics.json", "metrics_val.json"):
        if (run_dir / name).is_file():
            return read_metrics_json(run_dir / name)
    return {}


def train(cfg: DictConfig) -> dict[str, Any]:
    """Fits the model, resuming from ``ckpt_path`` or the run folder's ``last.ckpt``, then tests it.

    A killed run re-run with the same run folder continues from its last checkpoint: weights, optimizer,
    schedulers, step counters, RNG states, the data order and position in the epoch, and the logger's run
    (:mod:`dmm_align.resume`, :mod:`dmm_align.data.samplers`). A folder whose training is complete and whose
    ``metrics.json`` exists is not trained again: its stored test metrics are returned. Checkpoints are
    written atomically (:class:`~dmm_align.resume.AtomicCheckpointIO`).

    Returns:
        The test summary (or the last validation summary when ``test_after_fit`` is false).
    """
    L.seed_everything(cfg.seed, workers=True)
    run_dir = _run_dir(cfg)
    last = run_dir / "checkpoints" / "last.ckpt"
    finished = finished_run(cfg, run_dir, last)
    if finished is not None:
        log.info("%s holds a finished training run (metrics.json, checkpoint at the configured budget): not "
                 "training it again; use another hydra.run.dir or raise the budget to continue", run_dir)
        return finished
    own = _row_in_own_process(cfg, "train", run_dir)
    if own is not None:
        return own
    if _is_rank_zero():
        _save_config(cfg, run_dir)
    datamodule = instantiate(cfg.data, _convert_="partial")
    model = build_model(cfg)
    if not model.is_trainable:
        raise ValueError(f"model {model.preset_name!r} has no trainable parameters; evaluate it with `dmm-align eval`")
    callbacks = _training_callbacks(cfg)
    metrics = _metrics_callback(callbacks)
    resume = cfg.get("ckpt_path")
    if resume is None and last.is_file():
        resume = str(last)
        log.info("resuming from %s", last)
    if resume is None and cfg.get("init_weights"):
        fresh = initialize_from_checkpoint(model, cfg.init_weights)
        log.info("weights from %s (stages at their initialization: %s)", cfg.init_weights, ", ".join(fresh) or "none")
    loggers = _training_loggers(cfg, resuming=resume is not None and Path(resume) == last)
    try:
        with _quiet_lightning():
            trainer = _trainer(cfg, callbacks, loggers, run_dir, plugins=[AtomicCheckpointIO()])
            with child_command("train", trainer):
                fit_started = time.perf_counter()
                trainer.fit(model, datamodule=datamodule, ckpt_path=resume, weights_only=True)
                fit_seconds = time.perf_counter() - fit_started
                _save_final_checkpoint(trainer)
                if model.last_validated_step != trainer.global_step:
                    # a run that stops on max_steps mid-epoch has not validated its final weights yet
                    trainer.validate(model, datamodule=datamodule, verbose=False)
                if trainer.is_global_zero:
                    _record_fit_time(run_dir, fit_seconds, trainer.global_step)
                if "val" in metrics.summaries and trainer.is_global_zero:
                    write_metrics_json(run_dir / "metrics_val.json", metrics.summaries["val"], split="val",
                                       extra_poses=metrics.extra_summaries.get("val"))
                if not cfg.get("test_after_fit", True):
                    return metrics.summaries.get("val", {})
                _set_test_iterations(model, cfg.get("test_ransac_iterations"))
                test_started = time.perf_counter()
                trainer.test(model, datamodule=datamodule, verbose=False)
                if trainer.is_global_zero:
                    _record_test_time(run_dir, time.perf_counter() - test_started)
                return metrics.summaries["test"]
    finally:
        _finish_loggers(loggers)


TIMING_FILE = "timing.json"
"""Where a training run keeps how long its parts took: ``{"fit": [{"seconds", "end_step"}, ...], "test_seconds"}``,
one ``fit`` entry per attempt (a resumed run appends one), so budgets are timed without their test."""


def _read_timing(run_dir: Path) -> dict[str, Any]:
    path = run_dir / TIMING_FILE
    try:
        timing = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, json.JSONDecodeError):
        log.warning("%s: unreadable, starting it again", path)
        timing = {}
    return timing if isinstance(timing, dict) else {}


def _record_fit_time(run_dir: Path, seconds: float, end_step: int) -> None:
    timing = _read_timing(run_dir)
    timing["fit"] = [*timing.get("fit", []), {"seconds": round(seconds, 1), "end_step": int(end_step)}]
    write_json_atomic(run_dir / TIMING_FILE, timing)


def _record_test_time(run_dir: Path, seconds: float) -> None:
    timing = _read_timing(run_dir)
    timing["test_seconds"] = round(seconds, 1)
    write_json_atomic(run_dir / TIMING_FILE, timing)


def fit_seconds(run_dir: str | Path) -> float | None:
    """The training time of a run folder (its attempts' fit times summed, the final test excluded), None when it
    has no ``timing.json``."""
    fits = _read_timing(Path(run_dir)).get("fit")
    return round(sum(float(f["seconds"]) for f in fits), 1) if fits else None


def _check_split(cfg: DictConfig) -> None:
    """Raises ValueError for a ``split`` that is not test / val, or val with validation switched off."""
    split = cfg.get("split", "test")
    if split not in ("test", "val"):
        raise ValueError(f"split must be 'test' or 'val', got {split!r}")
    if split == "val" and cfg.trainer.get("limit_val_batches") in (0, 0.0):
        # an experiment without validation (e.g. the demo) sets 0: Lightning would then validate nothing
        raise ValueError("split=val: trainer.limit_val_batches is 0 (this experiment validates nothing); "
                         "add trainer.limit_val_batches=1.0")


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Tests a preset or a checkpoint on ``cfg.split``: metrics.json (test) or metrics_val.json (val) in the run folder.

    ``fine_chance: true`` builds the model with its fine formulation replaced by a random point of the
    patch per pixel (:func:`load_model_from_checkpoint`): chance on the model's own coarse stage.
    """
    _check_split(cfg)
    L.seed_everything(cfg.seed, workers=True)
    run_dir = _run_dir(cfg)
    own = _row_in_own_process(cfg, "eval", run_dir)
    if own is not None:
        return own
    if _is_rank_zero():
        _save_config(cfg, run_dir)
    datamodule = instantiate(cfg.data, _convert_="partial")
    fine_chance_seed = int(cfg.seed) if cfg.get("fine_chance") else None
    if cfg.get("ckpt_path"):
        override = cfg.get("model_override") or {}
        override = OmegaConf.to_container(override, resolve=True) if isinstance(override, DictConfig) else override
        model = load_model_from_checkpoint(cfg.ckpt_path, fine_chance_seed, override)
    elif cfg.get("model_override"):
        raise ValueError("model_override changes a checkpoint's stored model config: set ckpt_path "
                         "(for a preset, override model.* directly)")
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
            with child_command("eval", trainer):
                if split == "test":
                    trainer.test(model, datamodule=datamodule, verbose=False)
                    return metrics.summaries["test"]
                trainer.validate(model, datamodule=datamodule, verbose=False)
                if trainer.is_global_zero:
                    write_metrics_json(run_dir / "metrics_val.json", metrics.summaries["val"], split="val",
                                       extra_poses=metrics.extra_summaries.get("val"))
                return metrics.summaries["val"]
    finally:
        _finish_loggers(loggers)
