"""Structured-config schemas (registered in Hydra's ConfigStore) and config composition helpers.

Each group's YAML options start from their schema (``defaults: [/schema/<group>@_here_, _self_]``), so a
misspelled key in any option file or override is an error that names the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from dmm_align.data.dataset import AugmentConfig
from dmm_align.data.pairs import PairParams
from dmm_align.paths import ABLATIONS_DIR, CONF_DIR, REPO_ROOT

__all__ = ["register_schemas", "compose", "searchpath_override"]


def _mutable_schema(cls: type) -> type:
    """A mutable dataclass with the fields, types and defaults of a frozen parameter dataclass, so the
    config schema and the code it configures cannot drift apart."""
    hints = get_type_hints(cls)
    return make_dataclass(
        f"{cls.__name__}Schema", [(f.name, hints[f.name], field(default=f.default)) for f in fields(cls)]
    )


PairsSchema = _mutable_schema(PairParams)
AugmentSchema = _mutable_schema(AugmentConfig)


@dataclass
class MaxPairsSchema:
    train: int | None = None
    val: int | None = None
    test: int | None = None


@dataclass
class DataSchema:
    _target_: str = "dmm_align.data.datamodule.PairDataModule"
    reader: Any = MISSING
    name: str = MISSING
    root: str | None = None
    raw_root: str | None = None
    test_root: str | None = None
    cache_dir: str = "${paths.cache_dir}"
    splits: Any = None
    # the pair construction's depth cut-off and overlap distance are the protocol's
    pairs: PairsSchema = field(
        default_factory=lambda: PairsSchema(max_depth="${protocol.max_depth_m}", overlap_distance="${protocol.patch_3d_m}")
    )
    pose_tolerance: float = 1e-3
    on_bad_frame: str = "error"
    image_height: int = "${scale.image_height}"  # type: ignore[assignment]
    image_width: int = "${scale.image_width}"  # type: ignore[assignment]
    grayscale: bool = True
    point_cap: int | None = "${scale.point_cap}"  # type: ignore[assignment]
    batch_size: int = 1
    num_workers: int = 0
    # the loader (its workers) builds each batch's point graph with the model's recipe
    pyramid_in_loader: bool = False
    # decoded images and depths kept in memory per split and process, MiB (0: none); a frame seen again is not
    # decoded again (a 640 x 480 image and depth: 1.5 MiB, about 10 ms to decode)
    frame_cache_mb: float = 1024.0
    augment: AugmentSchema = field(default_factory=AugmentSchema)
    occlusion_ratio: float = 0.0
    occlusion_ball_radius: float = 0.15
    max_pairs: MaxPairsSchema = field(default_factory=MaxPairsSchema)
    seed: int = "${seed}"  # type: ignore[assignment]
    progress: bool = True


@dataclass
class ScaleSchema:
    """Sizes only: the same stages at every scale."""

    name: str = MISSING
    image_height: int = MISSING
    image_width: int = MISSING
    point_cap: int | None = MISSING
    img_channels: list[int] = MISSING
    pcd_init_dim: int = MISSING
    feature_dim_c: int = MISSING
    feature_dim_f: int = MISSING
    hidden_dim: int = MISSING
    num_heads: int = MISSING
    voxel_size: float = MISSING
    fine_stride: int = MISSING
    patch_size: int = MISSING
    patch_points: int = MISSING
    neighbor_limits: list[int] = MISSING


@dataclass
class TrainerSchema:
    _target_: str = "lightning.Trainer"
    accelerator: str = "auto"
    devices: Any = "auto"
    strategy: Any = "auto"
    num_nodes: int = 1
    precision: Any = "32-true"
    max_epochs: int | None = None
    max_steps: int = -1
    max_time: str | None = None
    limit_train_batches: Any = None
    limit_val_batches: Any = None
    limit_test_batches: Any = None
    val_check_interval: Any = None
    check_val_every_n_epoch: int | None = 1
    num_sanity_val_steps: int = 0
    log_every_n_steps: int = 10
    gradient_clip_val: float | None = None
    accumulate_grad_batches: int = 1
    deterministic: Any = False
    benchmark: bool | None = None
    fast_dev_run: Any = False
    enable_progress_bar: bool = True
    enable_model_summary: bool = True
    enable_checkpointing: bool = True
    default_root_dir: str | None = None


@dataclass
class ProtocolSchema:
    """The evaluation protocol's constants, shared by metrics, ground truth, data and pose solver."""

    name: str = MISSING
    inlier_m: float = MISSING
    fmr_ratio: float = MISSING
    rmse_m: float = MISSING
    patch_3d_m: float = MISSING
    patch_2d_px: float = MISSING
    max_depth_m: float = MISSING
    ransac_px: float = MISSING
    ransac_iterations: int = MISSING


@dataclass
class PathsSchema:
    root_dir: str = MISSING
    shared_dir: str = MISSING
    data_dir: str = MISSING
    cache_dir: str = MISSING
    output_dir: str = MISSING
    run_dir: str = MISSING


_SCHEMAS = {
    "data": DataSchema,
    "scale": ScaleSchema,
    "trainer": TrainerSchema,
    "paths": PathsSchema,
    "protocol": ProtocolSchema,
}


def register_schemas() -> None:
    """Stores the schemas as ``schema/<group>`` and registers the resolvers ``dmm_root`` (the repository)
    and ``dmm_mul`` (a product of numbers). Idempotent."""
    store = ConfigStore.instance()
    for group, schema in _SCHEMAS.items():
        store.store(group="schema", name=group, node=schema)
    if not OmegaConf.has_resolver("dmm_root"):
        OmegaConf.register_new_resolver("dmm_root", lambda: str(REPO_ROOT))
    if not OmegaConf.has_resolver("dmm_mul"):
        OmegaConf.register_new_resolver("dmm_mul", lambda *factors: math.prod(factors))


def searchpath_override() -> str:
    """The override that puts ``ablations/`` on Hydra's search path (the ``ablation`` group lives there)."""
    return f"hydra.searchpath=[file://{ABLATIONS_DIR}]"


def compose(config_name: str = "train", overrides: list[str] | None = None, return_hydra_config: bool = False) -> DictConfig:
    """Composes a config outside a Hydra app (tests, notebooks), as ``dmm-align`` would.

    Args:
        config_name: ``train`` or ``eval``.
        overrides: Hydra overrides.
        return_hydra_config: keep the ``hydra`` node (needed to resolve ``${hydra:...}``).
    """
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    register_schemas()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return hydra_compose(
            config_name=config_name,
            overrides=[*(overrides or []), searchpath_override()],
            return_hydra_config=return_hydra_config,
        )
