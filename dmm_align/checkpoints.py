"""Reading checkpoints safely, and migrating older ones to the current config layout.

A checkpoint is read with ``torch.load(weights_only=True)``: tensors, containers and plain values only, so
loading a file never runs code from it. Each checkpoint carries the resolved run config
(``dmm_align_config``) and its layout version (``dmm_align_config_version``; absent = 1):

- version 1: one ``model.matching`` component held the coarse stage, the fine formulation and the
  extraction rule (``CoarseToFineMatching`` and its subclasses, ``OracleMatching``, ``RandomMatching``),
  and ``model.distillation`` the teacher;
- version 2: the staged axes ``coarse``, ``fine`` (with its ``formulation``), ``extraction``, ``geometry``,
  ``teacher`` and ``loop``.

:func:`migrate_config` and :func:`migrate_state_dict` turn a version-1 checkpoint into version 2 with the
same numbers.
"""

from __future__ import annotations

import copy
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "CONFIG_KEY",
    "CONFIG_VERSION_KEY",
    "CONFIG_VERSION",
    "read_checkpoint",
    "checkpoint_version",
    "migrate_config",
    "migrate_state_dict",
]

CONFIG_KEY = "dmm_align_config"
CONFIG_VERSION_KEY = "dmm_align_config_version"
CONFIG_VERSION = 2



class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, unreadable, unsafe, or not of a model this code builds.
    The message names the file and the problem."""


_PKG = "dmm_align.models"
_V1_MATCHERS = f"{_PKG}.matching.matchers."
# v1 matcher class -> (v2 formulation target, the formulation's own keys, the class's extraction threshold)
_V1_FORMULATIONS: dict[str, tuple[str, tuple[str, ...], float]] = {
    "MutualTopKMatching": (f"{_PKG}.matching.formulations.MutualTopK", ("k",), 0.75),
    "StrictDSMatching": (f"{_PKG}.matching.formulations.StrictDS", ("iterations", "temperature"), 0.1),
    "PartialDSMatching": (f"{_PKG}.matching.formulations.PartialDS", ("iterations", "temperature", "init_mass"), 0.1),
    "PartialDSDustbinMatching": (
        f"{_PKG}.matching.formulations.PartialDSDustbin", ("iterations", "init_alpha", "temperature"), 0.1,
    ),
    "RandomInPatchesMatching": (f"{_PKG}.matching.formulations.RandomAssignment", ("seed",), 0.0),
}
_V1_FINE_KEYS = (
    "num_candidates", "distance_3d", "distance_2d", "gt_mutual", "descriptor_correspondences",
    "descriptor_negative_3d", "descriptor_negative_2d",
)
# v1 extraction keys -> v2 BestPerRow keys
_V1_EXTRACTION_KEYS = {
    "reject_dustbin_rows": "reject_dustbin_rows",
    "mutual_extraction": "mutual",
    "max_correspondences": "max_correspondences",
    "rank_by_score": "rank_by_score",
}
# v1 state-dict prefixes -> v2
_V1_PREFIXES = (("matching.coarse.", "coarse."), ("matching.formulation.", "fine.formulation."))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Loads a checkpoint's tensors and plain values; never runs code stored in the file.

    Raises:
        CheckpointError: the file does not exist, is not a readable checkpoint (truncated, random bytes, not a
            torch file) or holds objects beyond tensors and plain containers; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a cut-off one has no directory
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not a torch file)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path}: the checkpoint holds objects other than tensors and plain values, which dmm-align does not "
            f"load (loading them could run code from the file): {str(error).splitlines()[0]}"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError) as error:
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not a torch file): {error}") from None
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"{path}: a checkpoint is a dict, got {type(checkpoint).__name__}")
    return checkpoint


def checkpoint_version(checkpoint: dict[str, Any]) -> int:
    """The layout version of a checkpoint's stored config (1 when it records none)."""
    return int(checkpoint.get(CONFIG_VERSION_KEY, 1))


_RESNET_FPN = f"{_PKG}.image.resnet_fpn.ResNetFPN"


def migrate_config(config: dict[str, Any], version: int) -> dict[str, Any]:
    """A run config of layout ``version`` in the current layout (a new dict; the input is left as it is).

    Raises:
        CheckpointError: for a version newer than this code knows, or a version-1 matcher it cannot map.
    """
    if version > CONFIG_VERSION:
        raise CheckpointError(f"config layout version {version} is newer than this dmm-align's ({CONFIG_VERSION})")
    config = copy.deepcopy(config)
    if version == 1 and "model" in config:
        config["model"] = _model_v1_to_v2(config["model"])
    image_backbone = (config.get("model") or {}).get("image_backbone")
    if isinstance(image_backbone, dict) and image_backbone.get("_target_") == _RESNET_FPN:
        # written before the encoder had a precision: it computed in float32
        image_backbone.setdefault("precision", "float32")
    return config


def migrate_state_dict(state_dict: dict[str, torch.Tensor], version: int) -> dict[str, torch.Tensor]:
    """Module weights of layout ``version`` under the current parameter names."""
    if version >= CONFIG_VERSION:
        return dict(state_dict)
    renamed = {}
    for key, value in state_dict.items():
        for old, new in _V1_PREFIXES:
            if key.startswith(old):
                key = new + key[len(old):]
                break
        renamed[key] = value
    return renamed


def _model_v1_to_v2(model: dict[str, Any]) -> dict[str, Any]:
    """The model node: ``matching`` split into the staged axes, ``distillation`` renamed ``teacher``."""
    model = dict(model)
    matching = model.pop("matching")
    model.pop("distillation", None)
    model["teacher"] = {"_target_": f"{_PKG}.identity.NoTeacher"}
    model.setdefault("refinement", {"_target_": f"{_PKG}.identity.NoRefinement"})
    model.setdefault("hinge", {"_target_": f"{_PKG}.identity.NoHinge"})
    model["geometry"] = {"_target_": f"{_PKG}.loop.ZBufferGeometry"}
    model["loop"] = {"_target_": f"{_PKG}.loop.LoopSettings", "iterations": 0}
    target = matching["_target_"]
    if target == f"{_PKG}.oracle.OracleMatching":
        model.update(_featureless(matching, f"{_PKG}.oracle.OracleExtraction"))
        return model
    if target == f"{_PKG}.oracle.RandomMatching":
        model.update(_featureless(matching, f"{_PKG}.oracle.RandomExtraction"))
        return model
    name = target.removeprefix(_V1_MATCHERS)
    if not target.startswith(_V1_MATCHERS) or name not in _V1_FORMULATIONS:
        raise CheckpointError(f"model.matching._target_ {target!r} is not a matcher of config layout version 1")
    formulation_target, formulation_keys, default_threshold = _V1_FORMULATIONS[name]
    threshold = matching.get("extraction_threshold", default_threshold)
    formulation = {"_target_": formulation_target, **{k: matching[k] for k in formulation_keys if k in matching}}
    if name == "MutualTopKMatching":
        formulation["threshold"] = threshold
    coarse = dict(matching["coarse"])
    for key in ("distance_3d", "distance_2d"):
        if key in matching:
            coarse[key] = matching[key]
    model["coarse"] = coarse
    model["fine"] = {
        "_target_": f"{_PKG}.matching.fine.LocalMatching",
        "formulation": formulation,
        **{k: matching[k] for k in _V1_FINE_KEYS if k in matching},
    }
    model["extraction"] = {
        "_target_": f"{_PKG}.matching.extraction.BestPerRow",
        "threshold": threshold,
        **{new: matching[old] for old, new in _V1_EXTRACTION_KEYS.items() if old in matching},
    }
    return model


def _featureless(matching: dict[str, Any], extraction_target: str) -> dict[str, Any]:
    """The axes of a version-1 matcher that read no features (the oracle, global chance)."""
    return {
        "coarse": {"_target_": f"{_PKG}.matching.coarse.NoCoarse"},
        "fine": {"_target_": f"{_PKG}.matching.fine.NoFine"},
        "extraction": {**{k: v for k, v in matching.items() if k != "_target_"}, "_target_": extraction_target},
    }


TRAINING_ONLY_STAGES = ("teacher",)
"""Stages that run only in training: an inference checkpoint leaves their weights out."""

NO_TEACHER = {"_target_": "dmm_align.models.identity.NoTeacher"}


def inference_checkpoint(checkpoint: dict[str, Any], path: str | Path = "<checkpoint>") -> dict[str, Any]:
    """A trained checkpoint without its training-only branches: the teacher's weights dropped and its config
    replaced by no teacher, the optimizer and trainer state left out. The evaluated outputs are unchanged (the
    teacher never runs in evaluation), and ``dmm-align eval ckpt_path=`` loads it like any checkpoint.

    Raises:
        CheckpointError: naming ``path`` when it holds no dmm-align config and weights.
    """
    if CONFIG_KEY not in checkpoint or "state_dict" not in checkpoint:
        raise CheckpointError(f"{path}: not a dmm-align checkpoint (it needs {CONFIG_KEY!r} and 'state_dict')")
    version = checkpoint_version(checkpoint)
    config = migrate_config(checkpoint[CONFIG_KEY], version)
    config = {**config, "model": {**config["model"], "teacher": dict(NO_TEACHER)}}
    state_dict = {
        key: value for key, value in migrate_state_dict(checkpoint["state_dict"], version).items()
        if key.split(".", 1)[0] not in TRAINING_ONLY_STAGES
    }
    return {"state_dict": state_dict, CONFIG_KEY: config, CONFIG_VERSION_KEY: CONFIG_VERSION}
