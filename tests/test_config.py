"""Composition of every config group option, schema validation and scale consistency."""

from __future__ import annotations

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from dmm_align.config import compose
from dmm_align.paths import CONF_DIR

GROUPS = ["data", "model", "scale", "trainer", "logger", "experiment"]


def _options(group: str) -> list[str]:
    return sorted(path.stem for path in (CONF_DIR / group).glob("*.yaml"))


@pytest.mark.parametrize("config_name", ["train", "eval"])
@pytest.mark.parametrize("group", GROUPS)
def test_every_option_composes_and_resolves(config_name: str, group: str) -> None:
    for option in _options(group):
        cfg = compose(config_name, [f"{group}={option}"], return_hydra_config=True)
        cfg.paths.run_dir = "/tmp/unused"
        OmegaConf.resolve(cfg.data)
        OmegaConf.resolve(cfg.model)
        assert cfg.task_name


def test_top_level_keys() -> None:
    cfg = compose("train")
    assert cfg.seed == 0 and cfg.ckpt_path is None
    groups = [key for key in cfg if key in ("paths", "scale", "data", "model", "trainer", "logger", "callbacks")]
    assert groups == ["paths", "scale", "data", "model", "trainer", "logger", "callbacks"]


def test_experiment_overrides_top_level_keys() -> None:
    cfg = compose("train", ["experiment=demo"], return_hydra_config=True)
    assert cfg.task_name == "demo" and cfg.model.name == "strict_ds" and cfg.trainer.max_steps == 1000
    assert compose("train", ["experiment=smoke_train"]).test_ransac_iterations == 5000


@pytest.mark.parametrize("override", ["data.raw_rot=x", "scale.image_hieght=3", "trainer.max_epoch=3", "sed=1"])
def test_misspelled_key_is_rejected_with_its_name(override: str) -> None:
    key = override.split("=")[0]
    with pytest.raises(ConfigCompositionException, match=key.replace(".", r"\.")):
        compose("train", [override])


def test_misspelled_key_in_a_yaml_file_is_rejected(tmp_path) -> None:
    experiment = CONF_DIR / "experiment" / "_test_misspelled.yaml"
    experiment.write_text("# @package _global_\ndata:\n  pose_tolerence: 0.1\n")
    try:
        with pytest.raises(ConfigCompositionException) as info:
            compose("train", ["experiment=_test_misspelled"])
        assert "pose_tolerence" in str(info.value.__cause__ or info.value)
    finally:
        experiment.unlink()


def test_unknown_option_lists_valid_ones() -> None:
    with pytest.raises(Exception) as info:
        compose("train", ["model=nonexistent"])
    text = str(info.value)
    assert "model/nonexistent" in text and "oracle" in text


def test_scales_differ_only_in_sizes() -> None:
    cpu, paper = (OmegaConf.to_container(compose("train", [f"scale={s}"]).scale) for s in ("cpu", "paper"))
    assert cpu.keys() == paper.keys()
    for key in cpu:
        if key != "name":
            assert type(cpu[key]) is type(paper[key]), key
            if isinstance(cpu[key], list):
                assert len(cpu[key]) == len(paper[key]), f"{key}: different number of stages"


def test_cpu_dense_is_cpu_at_the_paper_level0_voxel_with_fragments_whole() -> None:
    cpu, dense = (OmegaConf.to_container(compose("train", [f"scale={s}"]).scale) for s in ("cpu", "cpu_dense"))
    changed = {key for key in cpu if cpu[key] != dense[key]}
    assert changed == {"name", "point_cap", "voxel_size"}
    assert dense["voxel_size"] == 0.025 and dense["point_cap"] >= 30000


def test_dense_redkitchen_budgets_are_the_hour_budgets_at_cpu_dense_without_validation() -> None:
    def resolved(overrides: list[str]) -> dict:
        return OmegaConf.to_container(compose("train", ["data=redkitchen", *overrides]))

    without_validation = ["trainer.limit_val_batches=0", "trainer.val_check_interval=1000000",
                          "trainer.check_val_every_n_epoch=null"]
    for dense, plain in (("bench_redkitchen_dense_hour", "bench_redkitchen_hour"),
                         ("bench_redkitchen_dense_long", "bench_redkitchen_long")):
        expected = resolved([f"experiment={plain}", "scale=cpu_dense", *without_validation])
        assert resolved([f"experiment={dense}"]) == expected, dense
    assert compose("train", ["experiment=bench_redkitchen_dense_long"]).trainer.max_steps == 6000
