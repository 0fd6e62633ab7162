"""The numerical guard: no NaN or Inf reaches the optimizer.

:class:`NumericalGuard` (``callbacks.numerical_guard``) looks at every optimizer step, after the backward
pass and before the update: when the training loss (``RegistrationModule.last_train_loss``) or any gradient
is not finite, the step is skipped (every gradient is dropped, so the optimizer leaves the parameters and its
own state alone), counted and logged as ``train/skipped_steps``. Under ``torch.distributed`` the decision
is all-reduced, so every rank skips the same steps (their weights stay identical). After
``max_consecutive_skips`` skipped steps in a row training stops with :class:`NonFiniteTrainingError`.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import torch

__all__ = ["NonFiniteTrainingError", "NumericalGuard", "non_finite"]

log = logging.getLogger(__name__)


class NonFiniteTrainingError(RuntimeError):
    """Training produced a non-finite loss or gradients for too many steps in a row."""


def non_finite(loss: torch.Tensor | None, optimizer: torch.optim.Optimizer, check_gradients: bool = True) -> torch.Tensor:
    """A 0-dim float tensor: 1 when ``loss`` or a gradient of ``optimizer``'s parameters is NaN / Inf, else 0."""
    device = None
    flags = []
    if loss is not None:
        flags.append(~torch.isfinite(loss.detach()).all())
        device = loss.device
    if check_gradients:
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        if grads:
            flags.append(_any_non_finite(grads))
            device = device if device is not None else grads[0].device
    if not flags:
        return torch.zeros((), device=device)
    return torch.stack([f.to(device) for f in flags]).any().float()


def _any_non_finite(tensors: list[torch.Tensor]) -> torch.Tensor:
    """A 0-dim bool tensor: whether any element of ``tensors`` is NaN / Inf.

    A NaN or Inf element makes its tensor's sum NaN or Inf, so finite sums clear every tensor at once (one
    reduction each, several times cheaper than an elementwise test per tensor); a tensor whose sum is not
    finite may only have overflowed, and is tested element by element.
    """
    sums = torch.stack([tensor.detach().sum().to(tensors[0].device) for tensor in tensors])
    suspects = (~torch.isfinite(sums)).nonzero().flatten().tolist()
    flag = torch.zeros((), dtype=torch.bool, device=tensors[0].device)
    for index in suspects:
        flag = flag | ~torch.isfinite(tensors[index]).all().to(flag.device)
    return flag


class NumericalGuard(L.Callback):
    """Skips optimizer steps whose loss or gradients are not finite; stops after too many in a row.

    Args:
        max_consecutive_skips: training stops with :class:`NonFiniteTrainingError` when this many optimizer
            steps in a row were skipped (<= 0: never).
        check_gradients: also check the gradients (not only the loss).

    Attributes:
        skipped: steps skipped so far (carried in checkpoints).
        consecutive: skipped steps since the last step taken.
    """

    def __init__(self, max_consecutive_skips: int = 10, check_gradients: bool = True) -> None:
        super().__init__()
        self.max_consecutive_skips = int(max_consecutive_skips)
        self.check_gradients = bool(check_gradients)
        self.skipped = 0
        self.consecutive = 0

    def state_dict(self) -> dict[str, Any]:
        return {"skipped": self.skipped, "consecutive": self.consecutive}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.skipped = int(state_dict.get("skipped", 0))
        self.consecutive = int(state_dict.get("consecutive", 0))

    def on_before_optimizer_step(
        self, trainer: L.Trainer, pl_module: L.LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        loss = getattr(pl_module, "last_train_loss", None)
        flag = non_finite(loss, optimizer, self.check_gradients)
        if trainer.world_size > 1:
            flag = trainer.strategy.reduce(flag.to(pl_module.device), reduce_op="sum")
        skip = bool(flag.item() > 0)
        if skip:
            for group in optimizer.param_groups:
                for param in group["params"]:
                    param.grad = None
            self.skipped += 1
            self.consecutive += 1
            log.warning(
                "global step %d: non-finite %s; optimizer step skipped (%d in a row, %d in all)",
                trainer.global_step, "loss or gradients" if self.check_gradients else "loss",
                self.consecutive, self.skipped,
            )
        else:
            self.consecutive = 0
        pl_module.log("train/skipped_steps", float(self.skipped), on_step=True, on_epoch=False, batch_size=1)
        if skip and 0 < self.max_consecutive_skips <= self.consecutive:
            raise NonFiniteTrainingError(
                f"training stopped at global step {trainer.global_step}: {self.consecutive} optimizer steps in a "
                f"row had a non-finite loss or gradients ({self.skipped} skipped in all); see the "
                "train/skipped_steps log, or raise callbacks.numerical_guard.max_consecutive_skips"
            )
