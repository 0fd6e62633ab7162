"""Checkpoints are read without running code from them, and bad files are clear errors naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dmm_align.checkpoints import CONFIG_VERSION, CheckpointError, checkpoint_version, migrate_config, read_checkpoint

FIXTURE = Path(__file__).parent / "fixtures" / "golden" / "partial_ds_dustbin_b2c118d.ckpt"


class _RunsCode:
    """Unpickling this object would call ``Path.touch`` on the marker (code from the file)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_lightning_checkpoint_reads_as_plain_values() -> None:
    checkpoint = read_checkpoint(FIXTURE)
    assert checkpoint_version(checkpoint) == 1 and "state_dict" in checkpoint and "dmm_align_config" in checkpoint


def test_a_missing_checkpoint_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="nope.ckpt: checkpoint not found"):
        read_checkpoint(tmp_path / "nope.ckpt")


@pytest.mark.parametrize("content", ["random", "truncated"])
def test_an_unreadable_checkpoint_names_the_file(tmp_path: Path, content: str) -> None:
    path = tmp_path / f"{content}.ckpt"
    data = FIXTURE.read_bytes()
    path.write_bytes(data[: len(data) // 2] if content == "truncated" else torch.randint(0, 256, (4096,), dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(CheckpointError, match=f"{content}.ckpt: not a readable checkpoint"):
        read_checkpoint(path)


def test_a_crafted_checkpoint_runs_no_code(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "crafted.ckpt"
    torch.save({"state_dict": {}, "payload": _RunsCode(marker)}, path)
    with pytest.raises(CheckpointError, match="crafted.ckpt: the checkpoint holds objects other than tensors"):
        read_checkpoint(path)
    assert not marker.exists()


def test_migration_refuses_what_it_does_not_know() -> None:
    with pytest.raises(CheckpointError, match="newer than this dmm-align"):
        migrate_config({"model": {}}, CONFIG_VERSION + 1)
    with pytest.raises(CheckpointError, match="not a matcher of config layout version 1"):
        migrate_config({"model": {"matching": {"_target_": "somewhere.Else"}}}, 1)


@pytest.mark.parametrize("content", ["random"])
def test_eval_of_a_bad_checkpoint_is_one_message_and_exit_code_2(tmp_path: Path, content: str) -> None:
    import subprocess
    import sys

    path = tmp_path / f"{content}.ckpt"
    if content == "random":
        path.write_bytes(b"\x00not a checkpoint" * 100)
    result = subprocess.run(
        [sys.executable, "-m", "dmm_align.cli.main", "eval", f"ckpt_path={path}", "logger=none",
         f"hydra.run.dir={tmp_path / 'run'}"],
        capture_output=True, text=True, timeout=300,
    )
    output = result.stdout + result.stderr  # Hydra's log handler writes to stdout
    assert result.returncode == 2, output
    assert f"{content}.ckpt" in output and "Traceback" not in output


def test_model_override_changes_an_inference_setting_of_the_stored_model() -> None:
    from dmm_align.tasks import load_model_from_checkpoint

    stored = load_model_from_checkpoint(FIXTURE)
    changed = load_model_from_checkpoint(FIXTURE, model_override={"loop": {"iterations": 2}})
    assert stored.loop.iterations == 0 and changed.loop.iterations == 2
    for name, tensor in stored.state_dict().items():
        assert torch.equal(tensor, changed.state_dict()[name]), name


def test_model_override_of_a_key_the_checkpoint_lacks_names_it() -> None:
    from dmm_align.tasks import load_model_from_checkpoint

    with pytest.raises(CheckpointError, match=r"model_override\.loop\.iteratoins: the checkpoint's model config has no key"):
        load_model_from_checkpoint(FIXTURE, model_override={"loop": {"iteratoins": 2}})


def test_configs_from_before_the_encoder_precision_build_a_float32_encoder() -> None:
    target = "dmm_align.models.image.resnet_fpn.ResNetFPN"
    old = {"model": {"image_backbone": {"_target_": target, "in_channels": 1}}}
    migrated = migrate_config(old, CONFIG_VERSION)
    assert migrated["model"]["image_backbone"]["precision"] == "float32"
    assert "precision" not in old["model"]["image_backbone"]  # the stored config is left as it is
    chosen = {"model": {"image_backbone": {"_target_": target, "precision": "auto"}}}
    assert migrate_config(chosen, CONFIG_VERSION)["model"]["image_backbone"]["precision"] == "auto"
