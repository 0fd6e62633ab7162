"""Resuming a killed training run: atomic checkpoints, the resumable data order, continued logs, and an
end-to-end kill / re-run of ``dmm-align train`` against an uninterrupted run."""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from conftest import run_task
from dmm_align.checkpoints import read_checkpoint
from dmm_align.data.samplers import EpochSampler, ResumableDataLoader, ShardSampler, epoch_permutation
from dmm_align.paths import REPO_ROOT
from dmm_align.resume import (
    AtomicCheckpointIO,
    ContinuedCSVLogger,
    RandomStateCallback,
    continued_loggers,
    training_complete,
)
from stage_inputs import TINY_SCALE

# ---------------------------------------------------------------------------------------------- checkpoints


def test_a_failed_save_leaves_the_previous_checkpoint_loadable(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    io = AtomicCheckpointIO()
    path = tmp_path / "checkpoints" / "last.ckpt"
    io.save_checkpoint({"global_step": 4, "state_dict": {"w": torch.ones(3)}}, path)
    assert read_checkpoint(path)["global_step"] == 4

    real_save = torch.save

    def killed_mid_write(obj, handle, *args, **kwargs):
        handle.write(b"PK\x03\x04 partial bytes")  # a cut-off zip archive
        raise KeyboardInterrupt("killed during the save")

    monkeypatch.setattr(torch, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"global_step": 8, "state_dict": {"w": torch.zeros(3)}}, path)
    monkeypatch.setattr(torch, "save", real_save)
    assert read_checkpoint(path)["global_step"] == 4  # the previous checkpoint, whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.ckpt"]  # no temporary file left

    io.save_checkpoint({"global_step": 8}, path)
    assert read_checkpoint(path)["global_step"] == 8


def test_rng_states_round_trip_through_a_weights_only_checkpoint(tmp_path: Path) -> None:
    import random

    callback = RandomStateCallback()
    torch.manual_seed(3), np.random.seed(3), random.seed(3)
    state = callback.state_dict()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    AtomicCheckpointIO().save_checkpoint({"callbacks": {"rng": state}}, tmp_path / "c.ckpt")
    loaded = read_checkpoint(tmp_path / "c.ckpt")["callbacks"]["rng"]  # torch.load(weights_only=True)

    torch.manual_seed(0), np.random.seed(0), random.seed(0)
    callback = RandomStateCallback()
    callback.load_state_dict(loaded)

    class _Trainer:
        global_rank, world_size = 0, 1

    callback.on_train_start(_Trainer(), None)  # type: ignore[arg-type]
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1]) and expected[2] == again[2]


def test_training_complete_reads_the_budget() -> None:
    checkpoint = {"global_step": 12, "loops": {"fit_loop": {"epoch_progress": {"current": {"completed": 3}}}}}
    assert training_complete(checkpoint, OmegaConf.create({"max_steps": 12}))
    assert not training_complete(checkpoint, OmegaConf.create({"max_steps": 16}))
    assert training_complete(checkpoint, OmegaConf.create({"max_steps": -1, "max_epochs": 3}))
    assert not training_complete(checkpoint, OmegaConf.create({"max_steps": -1, "max_epochs": 4}))


# ---------------------------------------------------------------------------------------------- data order


def test_training_order_is_a_function_of_seed_and_epoch() -> None:
    data = range(11)
    first, again = EpochSampler(data, seed=5), EpochSampler(data, seed=5)
    for epoch in (0, 3):
        first.set_epoch(epoch), again.set_epoch(epoch)
        order = list(first)
        assert order == list(again) and [e for e, _ in order] == [epoch] * 11
        assert sorted(i for _, i in order) == list(range(11))
        assert [i for _, i in order] == epoch_permutation(11, 5, epoch).tolist()
    assert epoch_permutation(11, 5, 0).tolist() != epoch_permutation(11, 5, 1).tolist()
    assert epoch_permutation(11, 5, 0).tolist() != epoch_permutation(11, 6, 0).tolist()


def test_training_shards_pad_evenly_and_evaluation_shards_do_not() -> None:
    data = range(7)
    shards = [list(EpochSampler(data, seed=0, num_replicas=2, rank=r)) for r in (0, 1)]
    assert len(shards[0]) == len(shards[1]) == 4  # the same number of steps on every rank
    assert {i for shard in shards for _, i in shard} == set(range(7))

    evaluation = [list(ShardSampler(data, num_replicas=2, rank=r)) for r in (0, 1)]
    assert evaluation == [[0, 2, 4, 6], [1, 3, 5]]  # disjoint, every pair once, no padding
    assert [len(ShardSampler(data, num_replicas=2, rank=r)) for r in (0, 1)] == [4, 3]
    assert list(ShardSampler(data)) == list(range(7))


class _Keys(torch.utils.data.Dataset):
    """Ten samples that are their own keys."""

    def __len__(self) -> int:
        return 10

    def __getitem__(self, key: tuple[int, int]) -> tuple[int, int]:
        return key


def test_a_resumed_loader_skips_the_batches_already_trained_on() -> None:
    data = _Keys()
    consumed = {"batches": 0}

    def loader() -> ResumableDataLoader:
        return ResumableDataLoader(data, sampler=EpochSampler(data, seed=1), batch_size=3,
                                   collate_fn=lambda keys: keys, progress=lambda: (consumed["batches"], 4))

    full = loader()
    full.sampler.set_epoch(2)
    batches = list(full)
    consumed["batches"] = 2
    state = full.state_dict()
    assert state == {"epoch": 2, "samples": 6, "num_replicas": 1, "seed": 1}

    resumed = loader()
    resumed.load_state_dict(state)  # before the sampler's epoch is set, as Lightning does
    assert list(resumed) == batches[2:]
    assert [k for batch in list(resumed) for k in batch] == [k for batch in batches for k in batch]  # next: whole

    consumed["batches"] = 4  # saved at the end of the epoch: the next epoch starts from its beginning
    assert full.state_dict()["epoch"] == 3 and full.state_dict()["samples"] == 0


def test_augmentation_is_seeded_by_seed_epoch_and_index() -> None:
    from hydra.utils import instantiate

    from dmm_align.config import compose

    cfg = compose("train", ["data.progress=false", "paths.run_dir=/tmp/unused", "data.max_pairs.train=3"])
    dataset = instantiate(cfg.data, _convert_="partial").dataset("train")
    first, again, later = dataset[(0, 1)], dataset[(0, 1)], dataset[(1, 1)]
    assert torch.equal(first.points, again.points) and torch.equal(first.cloud_to_image, again.cloud_to_image)
    assert not torch.equal(first.cloud_to_image, later.cloud_to_image)
    assert torch.equal(dataset[1].cloud_to_image, first.cloud_to_image)  # dataset[i] is epoch `dataset.epoch` (0)


# ---------------------------------------------------------------------------------------------- logs


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_a_continued_csv_log_keeps_the_rows_before_the_resume_point(tmp_path: Path) -> None:
    log_dir = tmp_path / "csv" / "version_0"
    log_dir.mkdir(parents=True)
    lines = ["epoch,step,train/loss"] + [f"0,{step},{step}.5" for step in range(6)] + ["0,6"]  # the last cut off
    (log_dir / "metrics.csv").write_text("\n".join(lines) + "\n")

    logger = ContinuedCSVLogger(save_dir=str(tmp_path), name="csv", version=0)
    for step in (4, 5, 6):  # the resumed run logs from step 4 again
        logger.log_metrics({"train/loss": step + 0.25, "train/skipped_steps": 0.0}, step=step)
    logger.save()
    rows = _rows(log_dir / "metrics.csv")
    assert [(r["step"], r["train/loss"]) for r in rows] == [
        ("0", "0.5"), ("1", "1.5"), ("2", "2.5"), ("3", "3.5"), ("4", "4.25"), ("5", "5.25"), ("6", "6.25"),
    ]
    assert rows[0]["train/skipped_steps"] == "" and rows[-1]["train/skipped_steps"] == "0.0"


# ---------------------------------------------------------------------------------------------- end to end

RESUME_RUN = [
    "model=matr_baseline", "trainer=smoke", *TINY_SCALE,
    "trainer.max_steps=12", "trainer.max_epochs=100", "trainer.limit_train_batches=5", "trainer.limit_val_batches=1",
    "callbacks.checkpoint.every_n_train_steps=4", "logger=csv", "+logger.csv.flush_logs_every_n_steps=1",
    "data.max_pairs.val=1", "data.max_pairs.test=2", "data.progress=false",
    "test_ransac_iterations=200", "model.val_ransac_iterations=100",
]


def _train_command(run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "dmm_align.cli.main", "train", *RESUME_RUN, f"hydra.run.dir={run_dir}"]


def _environment() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


def _train(run_dir: Path) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(_train_command(run_dir), capture_output=True, text=True, cwd=REPO_ROOT,
                            env=_environment(), timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


def _train_losses(run_dir: Path) -> dict[int, str]:
    """step -> the logged training loss; each step logged once."""
    rows = [(int(r["step"]), r["train/loss"]) for r in _rows(run_dir / "csv" / "version_0" / "metrics.csv")
            if r.get("train/loss")]
    assert len({step for step, _ in rows}) == len(rows), f"a step logged twice: {[s for s, _ in rows]}"
    return dict(rows)


def _kill_after_checkpoints(run_dir: Path, saves: int) -> int:
    """Starts the training, SIGKILLs it once ``last.ckpt`` has been written ``saves`` times; returns the
    checkpoint's step."""
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    process = subprocess.Popen(_train_command(run_dir), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               cwd=REPO_ROOT, env=_environment(), start_new_session=True)
    seen: set[int] = set()
    deadline = time.monotonic() + 300
    try:
        while process.poll() is None and time.monotonic() < deadline:
            try:
                seen.add(checkpoint.stat().st_ino)  # each atomic save is a new file
            except FileNotFoundError:
                pass
            if len(seen) >= saves:
                os.killpg(process.pid, signal.SIGKILL)
                break
            time.sleep(0.01)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (run_dir / "metrics.json").exists()
    return int(read_checkpoint(checkpoint)["global_step"])


@pytest.mark.slow
def test_a_killed_run_continues_as_if_never_interrupted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    reference = tmp_path / "uninterrupted"
    uninterrupted = subprocess.Popen(_train_command(reference), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=REPO_ROOT, env=_environment())  # alongside the killed run

    run_dir = tmp_path / "killed"
    resumed_at = _kill_after_checkpoints(run_dir, saves=2)  # mid-epoch of the second epoch (5 batches each)
    output, _ = uninterrupted.communicate(timeout=300)
    assert uninterrupted.returncode == 0, output[-3000:]
    assert 0 < resumed_at < 12 and resumed_at % 5 != 0
    result = _train(run_dir)
    assert "resuming from" in result.stdout + result.stderr

    assert read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"] == 12
    expected, got = _train_losses(reference), _train_losses(run_dir)
    assert sorted(expected) == list(range(12))
    # the killed run's rows up to its checkpoint are kept where they had reached the file (the checkpoint
    # step's own row is logged after the save, so a kill right after it can lose that row); every row from
    # the resume point on is the resumed run's
    after = [step for step in expected if step >= resumed_at]
    assert set(after) <= set(got) <= set(expected)
    assert after and all(float(got[s]) == pytest.approx(float(expected[s]), abs=1e-6) for s in after)
    assert [got[s] for s in after] == [expected[s] for s in after]  # bitwise, as logged

    # exactly one set of final metrics, the uninterrupted run's
    assert json.loads((run_dir / "metrics.json").read_text()) == json.loads((reference / "metrics.json").read_text())
    test_rows = [r for r in _rows(run_dir / "csv" / "version_0" / "metrics.csv") if r.get("test/IR")]
    assert len(test_rows) == 1
    assert sorted(p.name for p in (run_dir / "csv").iterdir()) == ["version_0"]

    # a finished run folder is not trained again: the same command returns its stored metrics
    def stamps() -> list[int]:
        return [(run_dir / name).stat().st_mtime_ns for name in ("metrics.json", "checkpoints/last.ckpt", "config.yaml")]

    before = stamps()
    with caplog.at_level(logging.INFO, logger="dmm_align.tasks"):
        summary = run_task("train", RESUME_RUN, run_dir)
    assert "holds a finished training run" in caplog.text
    assert summary == json.loads((run_dir / "metrics.json").read_text()) and stamps() == before


def test_a_resumed_run_logs_into_the_wandb_run_and_csv_version_it_continues(tmp_path: Path) -> None:
    from hydra.utils import instantiate
    from lightning.pytorch.loggers import WandbLogger

    for name in ("offline-run-20260101_000000-older1", "offline-run-20260102_000000-newer2"):
        (tmp_path / "wandb" / name).mkdir(parents=True)
    (tmp_path / "csv" / "version_0").mkdir(parents=True)
    (tmp_path / "csv" / "version_1").mkdir(parents=True)
    configs = {
        "wandb": OmegaConf.create({"_target_": "lightning.pytorch.loggers.WandbLogger", "project": "p",
                                   "save_dir": str(tmp_path), "offline": True}),
        "csv": OmegaConf.create({"_target_": "lightning.pytorch.loggers.CSVLogger", "save_dir": str(tmp_path),
                                 "name": "csv"}),
    }
    wandb, csv_logger = continued_loggers(configs, instantiate)
    assert isinstance(wandb, WandbLogger) and wandb._wandb_init["id"] == "newer2"
    assert isinstance(csv_logger, ContinuedCSVLogger) and csv_logger.version == 1
