"""The numerical guard: degenerate pairs and non-finite losses never put NaN / Inf into the parameters."""

from __future__ import annotations

import dataclasses
import math
import warnings
from types import SimpleNamespace
from typing import Any

import lightning as L
import pytest
from lightning.fabric.utilities.warnings import PossibleUserWarning
import torch
from torch.utils.data import DataLoader

from dmm_align.config import compose
from dmm_align.geometry.se3 import make_transform, so3_exp
from dmm_align.numerics import NonFiniteTrainingError, NumericalGuard, non_finite
from dmm_align.tasks import build_model
from dmm_align.types import PairBatch
from stage_inputs import TINY_SCALE, two_plane_batch


def _model() -> Any:
    cfg = compose("train", ["model=matr_baseline", *TINY_SCALE, "+model.calibrate_neighbors=false",
                            "paths.run_dir=/tmp/unused", "logger=none"])
    torch.manual_seed(0)
    return build_model(cfg)


class _Probe(L.Callback):
    """Records, before the guard acts, whether each step's loss and gradients were finite."""

    def __init__(self) -> None:
        self.losses: list[float] = []
        self.bad: list[bool] = []

    def on_before_optimizer_step(self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer: Any) -> None:
        self.losses.append(float(pl_module.last_train_loss))
        self.bad.append(bool(non_finite(pl_module.last_train_loss, optimizer) > 0))


def _fit(model: Any, batch: PairBatch, steps: int, guard: NumericalGuard) -> _Probe:
    probe = _Probe()
    trainer = L.Trainer(
        accelerator="cpu", devices=1, max_steps=steps, max_epochs=1, limit_val_batches=0, logger=False,
        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False, callbacks=[probe, guard],
    )
    loader = DataLoader([batch] * steps, batch_size=None, collate_fn=lambda item: item)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*overridden `transfer_batch_to_device`.*")
        warnings.filterwarnings("ignore", category=PossibleUserWarning)  # no val loader, few batches
        trainer.fit(model, train_dataloaders=loader)
    return probe


def _translated(batch: PairBatch, offset: tuple[float, float, float]) -> torch.Tensor:
    shift = make_transform(torch.eye(3), torch.tensor(offset))
    return shift @ batch.cloud_to_image


def _degenerate(name: str) -> PairBatch:
    batch = two_plane_batch()
    if name == "no_overlap":  # the GT pose puts the cloud 50 m in front of the camera, far from the query depth
        return dataclasses.replace(batch, cloud_to_image=_translated(batch, (0.0, 0.0, 50.0)))
    if name == "behind_camera":  # every point behind the camera under the GT pose
        turn = make_transform(so3_exp(torch.tensor([0.0, math.pi, 0.0])), torch.zeros(3))
        return dataclasses.replace(batch, cloud_to_image=turn @ batch.cloud_to_image)
    if name == "constant_image":
        return dataclasses.replace(batch, image=torch.zeros_like(batch.image))
    if name == "empty_crop":  # a handful of points per cloud
        first, second = batch.points_of(0)[:6], batch.points_of(1)[:6]
        return dataclasses.replace(batch, points=torch.cat([first, second]), lengths=torch.tensor([6, 6]))
    raise KeyError(name)


@pytest.mark.parametrize("name", ["no_overlap", "behind_camera", "constant_image", "empty_crop"])
def test_degenerate_pairs_leave_the_parameters_finite(name: str) -> None:
    model = _model()
    guard = NumericalGuard(max_consecutive_skips=0)
    probe = _fit(model, _degenerate(name), steps=2, guard=guard)
    assert len(probe.bad) == 2
    assert guard.skipped == sum(probe.bad)  # every non-finite loss or gradient was skipped, and only those
    assert all(torch.isfinite(p).all() for p in model.parameters())


def test_a_non_finite_loss_is_skipped_and_counted() -> None:
    model = _model()
    model.loss_weights["coarse"] = float("nan")  # a stand-in loss weight: every step's loss is NaN
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    guard = NumericalGuard(max_consecutive_skips=10)
    probe = _fit(model, two_plane_batch(), steps=3, guard=guard)
    assert all(math.isnan(loss) for loss in probe.losses) and guard.skipped == guard.consecutive == 3
    assert all(torch.equal(before[name], p) for name, p in model.named_parameters())  # no step taken
    optimizer = model.trainer.optimizers[0]
    assert not optimizer.state  # the optimizer's moments were never touched


def test_too_many_skips_in_a_row_stop_training_with_a_clear_error() -> None:
    model = _model()
    model.loss_weights["coarse"] = float("inf")
    with pytest.raises(NonFiniteTrainingError, match=r"3 optimizer steps in a row had a non-finite loss"):
        _fit(model, two_plane_batch(), steps=6, guard=NumericalGuard(max_consecutive_skips=3))


def test_the_skip_is_decided_across_ranks() -> None:
    """Under DDP the flag is all-reduced: a rank with finite gradients skips when another rank's are not."""
    weight = torch.nn.Parameter(torch.ones(3))
    optimizer = torch.optim.SGD([weight], lr=0.1)
    logged: dict[str, float] = {}
    module = SimpleNamespace(last_train_loss=torch.tensor(1.0), device=torch.device("cpu"),
                             log=lambda name, value, **kwargs: logged.__setitem__(name, value))
    others_bad = {"value": 1.0}

    def reduce(tensor: torch.Tensor, reduce_op: str = "mean") -> torch.Tensor:
        assert reduce_op == "sum"
        return tensor + others_bad["value"]  # this rank's flag plus the other rank's

    trainer = SimpleNamespace(world_size=2, global_step=7, strategy=SimpleNamespace(reduce=reduce))
    guard = NumericalGuard(max_consecutive_skips=2)

    weight.grad = torch.ones(3)
    guard.on_before_optimizer_step(trainer, module, optimizer)  # type: ignore[arg-type]
    assert weight.grad is None and guard.skipped == 1 and logged["train/skipped_steps"] == 1.0

    others_bad["value"] = 0.0
    weight.grad = torch.ones(3)
    guard.on_before_optimizer_step(trainer, module, optimizer)  # type: ignore[arg-type]
    assert weight.grad is not None and guard.consecutive == 0 and guard.skipped == 1

    others_bad["value"] = 1.0
    guard.on_before_optimizer_step(trainer, module, optimizer)  # type: ignore[arg-type]
    with pytest.raises(NonFiniteTrainingError, match="2 optimizer steps in a row"):
        guard.on_before_optimizer_step(trainer, module, optimizer)  # type: ignore[arg-type]
    assert guard.state_dict() == {"skipped": 3, "consecutive": 2}


def test_non_finite_gradients_alone_are_caught() -> None:
    weight = torch.nn.Parameter(torch.ones(2))
    optimizer = torch.optim.SGD([weight], lr=0.1)
    weight.grad = torch.tensor([0.0, float("nan")])
    assert non_finite(torch.tensor(1.0), optimizer) == 1
    assert non_finite(torch.tensor(1.0), optimizer, check_gradients=False) == 0
    weight.grad = torch.zeros(2)
    assert non_finite(torch.tensor(float("inf")), optimizer) == 1
    assert non_finite(torch.tensor(2.0), optimizer) == 0


@pytest.mark.parametrize(
    ("grad", "expected"),
    [
        ([3.0e38, 3.0e38], 0),  # finite, though its float32 sum overflows
        ([float("inf"), float("-inf")], 1),  # the sum is NaN
        ([1.0, float("-inf")], 1),
        ([float("nan"), 1.0], 1),
    ],
)
def test_gradient_check_is_elementwise(grad: list[float], expected: int) -> None:
    weights = [torch.nn.Parameter(torch.ones(2)), torch.nn.Parameter(torch.ones(2))]
    optimizer = torch.optim.SGD(weights, lr=0.1)
    weights[0].grad = torch.zeros(2)
    weights[1].grad = torch.tensor(grad)
    assert non_finite(torch.tensor(1.0), optimizer) == expected
