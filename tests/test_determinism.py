"""The same seed gives bitwise the same training on CPU: parameters and logged losses after N steps.

(The synthetic benchmark's byte-identity for a seed is ``tests/test_synthetic.py::test_determinism``.)
"""

from __future__ import annotations

import csv
from pathlib import Path

import torch

from conftest import run_task
from dmm_align.checkpoints import read_checkpoint
from stage_inputs import TINY_SCALE

SHORT = [
    "model=matr_baseline", "trainer=smoke", *TINY_SCALE, "trainer.max_steps=5", "trainer.max_epochs=10",
    "trainer.limit_train_batches=3", "trainer.limit_val_batches=0", "test_after_fit=false", "logger=csv",
]


def _train(run_dir: Path, seed: int) -> tuple[dict[str, torch.Tensor], list[tuple[int, str]]]:
    run_task("train", [*SHORT, f"seed={seed}"], run_dir)
    checkpoint = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert checkpoint["global_step"] == 5
    with open(run_dir / "csv" / "version_0" / "metrics.csv", newline="") as handle:
        losses = [(int(row["step"]), row["train/loss"]) for row in csv.DictReader(handle) if row.get("train/loss")]
    return checkpoint["state_dict"], losses


def test_the_same_seed_trains_bitwise_the_same(tmp_path: Path) -> None:
    first, first_losses = _train(tmp_path / "a", seed=0)
    second, second_losses = _train(tmp_path / "b", seed=0)
    assert first.keys() == second.keys()
    different = [name for name in first if not torch.equal(first[name], second[name])]
    assert not different, f"parameters differ between two runs of seed 0: {different[:5]}"
    assert [step for step, _ in first_losses] == [0, 1, 2, 3, 4]
    assert first_losses == second_losses  # the logged text, digit for digit

    other, other_losses = _train(tmp_path / "c", seed=1)
    assert any(not torch.equal(first[name], other[name]) for name in first if first[name].is_floating_point())
    assert other_losses != first_losses


def test_the_pyramid_built_in_a_loader_worker_trains_bitwise_the_same(tmp_path: Path, monkeypatch) -> None:
    from dmm_align.models.point.kpconv_fpn import KPConvFPN

    built_here = []
    build = KPConvFPN.build_pyramid

    def counting(self, points, lengths):
        built_here.append(len(points))
        return build(self, points, lengths)

    monkeypatch.setattr(KPConvFPN, "build_pyramid", counting)
    reference, reference_losses = _train(tmp_path / "in-step", seed=0)
    assert len(built_here) == 5  # once per training step, in the step
    built_here.clear()
    run_task("train", [*SHORT, "seed=0", "data.pyramid_in_loader=true", "data.num_workers=1"], tmp_path / "loader")
    assert built_here == []  # every step used the graph its loader worker built
    checkpoint = read_checkpoint(tmp_path / "loader" / "checkpoints" / "last.ckpt")
    different = [name for name in reference if not torch.equal(reference[name], checkpoint["state_dict"][name])]
    assert not different, f"parameters differ with the graph built in the loader: {different[:5]}"
