"""Multi-process runs on the CPU (``trainer=ddp_cpu``: Lightning DDP over gloo, 2 processes).

Each process evaluates a disjoint share of the pairs (no padding), the metrics concatenate per-pair values
across processes, and the pose solver seeds RANSAC per pair: metrics equal a one-process run's, with each
pair counted once. A sweep with multi-process rows gives one run folder per row.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dmm_align.checkpoints import read_checkpoint
from dmm_align.geometry import apply_transform, project
from dmm_align.geometry.se3 import make_transform, so3_exp
from dmm_align.models.pose_solvers import RansacP3P
from dmm_align.types import Correspondences
from dmm_align.paths import REPO_ROOT
from stage_inputs import TINY_SCALE

CLI = [sys.executable, "-m", "dmm_align.cli.main"]
QUIET = ["logger=none", "data.progress=false", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false"]


def _start(args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})


def _finish(process: subprocess.Popen[str]) -> str:
    output, _ = process.communicate(timeout=400)
    assert process.returncode == 0, output[-4000:]
    return output


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.mark.slow
def test_two_processes_evaluate_an_odd_number_of_pairs_as_one(tmp_path: Path) -> None:
    # model=chance: random-weight coarse stage, a random point of the patch per pixel (seeded per pair), so
    # IR / PIR are non-trivial and depend on every pair's own randomness
    common = ["eval", "model=chance", "data=synthetic", "data.max_pairs.test=7", "test_ransac_iterations=1000",
              *TINY_SCALE, *QUIET]
    one = _start([*common, f"hydra.run.dir={tmp_path / 'one'}"])
    two = _start([*common, "trainer=ddp_cpu", f"hydra.run.dir={tmp_path / 'two'}"])
    _finish(one), _finish(two)
    single, parallel = _metrics(tmp_path / "one"), _metrics(tmp_path / "two")
    assert parallel["num_pairs"] == single["num_pairs"] == 7  # no pair padded in twice
    for key in ("IR", "FMR", "RR", "PIR"):
        assert parallel["overall"][key] == single["overall"][key], key
    assert parallel["per_scene"] == single["per_scene"] and parallel["num_failed"] == single["num_failed"]
    assert single["overall"]["PIR"] and single["overall"]["PIR"] > 0
    # both ranks wrote into the one run folder
    assert (tmp_path / "two" / "train_ddp_process_1.log").is_file()


@pytest.mark.slow
def test_a_sweep_of_multi_process_training_rows_makes_one_folder_per_row(tmp_path: Path) -> None:
    sweep, outputs = tmp_path / "sweep", tmp_path / "outputs"
    output = _finish(_start([
        "train", "-m", "model=matr_baseline", "seed=0,1", "trainer=ddp_cpu", *TINY_SCALE, *QUIET,
        "trainer.max_steps=3", "trainer.limit_val_batches=1", "data.max_pairs.val=2", "data.max_pairs.test=7",
        "test_ransac_iterations=200", "model.val_ransac_iterations=100",
        f"paths.output_dir={outputs}", f"hydra.sweep.dir={sweep}",
    ]))
    assert sorted(p.name for p in sweep.iterdir()) == ["0", "1", "multirun.yaml"], output[-3000:]
    assert not outputs.exists()  # no rank wrote a folder of its own
    for row, seed in (("0", 0), ("1", 1)):
        folder = sweep / row
        assert _metrics(folder)["num_pairs"] == 7
        assert (folder / "train_ddp_process_1.log").is_file()  # rank 1 ran in the row's folder
        assert f"seed: {seed}\n" in (folder / "config.yaml").read_text()
        checkpoint = read_checkpoint(folder / "checkpoints" / "last.ckpt")
        assert checkpoint["global_step"] == 3
        assert len(checkpoint["callbacks"]["RandomStateCallback"]["states"]) == 2  # both ranks' RNG states


def test_an_in_process_multi_process_run_is_refused_with_a_clear_error(tmp_path: Path) -> None:
    """The launcher starts the other ranks by re-running the command: in-process (tests, notebooks) that
    would re-run the calling program, so it is an error that says how to run it."""
    from conftest import run_task

    with pytest.raises(RuntimeError, match=r"dmm-align train\|eval trainer=ddp_cpu"):
        run_task("eval", ["model=oracle", "trainer=ddp_cpu", "data.max_pairs.test=2"], tmp_path / "run")


K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _pair(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixels, cloud points) of one pair: a random cloud seen under a pose, 40 % of its pixels outliers."""
    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(60, 3, generator=generator) * torch.tensor([2.0, 2.0, 1.0]) + torch.tensor([-1.0, -1.0, 2.0])
    pose = make_transform(so3_exp(torch.tensor([0.05, -0.1, 0.02]) * (seed + 1)), torch.tensor([0.1, 0.0, 0.2]))
    pixels, _ = project(apply_transform(points, pose), K)
    outliers = torch.rand(60, generator=generator) < 0.4
    pixels[outliers] = torch.rand(int(outliers.sum()), 2, generator=generator) * torch.tensor([640.0, 480.0])
    return pixels, points


def _solve(pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    correspondences = Correspondences(
        torch.cat([p for p, _ in pairs]), torch.cat([q for _, q in pairs]), torch.ones(sum(len(p) for p, _ in pairs)),
        torch.cat([torch.full((len(p),), b) for b, (p, _) in enumerate(pairs)]),
    )
    return RansacP3P(iterations=200).forward(correspondences, K.expand(len(pairs), 3, 3), len(pairs)).transform


def test_a_pairs_ransac_pose_does_not_depend_on_its_batch_or_rank() -> None:
    """RansacP3P seeds OpenCV's RNG before each pair's call: a pair's pose is the same alone, first or last in
    a batch, whichever rank evaluates it."""
    a, b, c = _pair(0), _pair(1), _pair(2)
    alone = _solve([a])[0]
    assert not torch.equal(alone, torch.eye(4))  # solved
    assert torch.equal(_solve([a, b])[0], alone) and torch.equal(_solve([c, b, a])[2], alone)
    assert torch.equal(_solve([b, c])[1], _solve([c])[0])
