"""The thin LightningModule: it composes the built components and runs one shared step."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from torch import Tensor

from dmm_align.models.base import Distillation, Hinge, ImageBackbone, Matching, PointBackbone, Refinement
from dmm_align.types import PairBatch, PoseEstimate, StepOutput

__all__ = ["RegistrationModule"]

CONFIG_KEY = "dmm_align_config"

log = logging.getLogger(__name__)


class RegistrationModule(L.LightningModule):
    """Features -> matching -> refinement -> hinge -> pose, with the teacher's losses at training time.

    Args:
        image_backbone, point_backbone, matching, refinement, hinge, distillation: built components.
        pose_solver: the evaluation pose solver (PnP-RANSAC).
        loss_weights: lambda per named loss term; every term a component emits must have one.
        optimizer: a partial of a torch optimizer (``_partial_: true`` in the config).
        scheduler: a partial of a torch LR scheduler, stepped per epoch.
        val_ransac_iterations: RANSAC iterations during validation (None: the solver's own).
        calibrate_neighbors: before training from scratch, set the point backbone's neighbour caps from the
            training clouds (as the reference does), when the backbone supports it.
        name: the preset name, for logs and tables.
    """

    def __init__(
        self,
        image_backbone: ImageBackbone,
        point_backbone: PointBackbone,
        matching: Matching,
        refinement: Refinement,
        hinge: Hinge,
        distillation: Distillation,
        pose_solver: torch.nn.Module,
        loss_weights: dict[str, float] | None = None,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        val_ransac_iterations: int | None = None,
        calibrate_neighbors: bool = True,
        name: str = "model",
    ) -> None:
        super().__init__()
        self.image_backbone = image_backbone
        self.point_backbone = point_backbone
        self.matching = matching
        self.refinement = refinement
        self.hinge = hinge
        self.distillation = distillation
        self.pose_solver = pose_solver
        self.loss_weights = dict(loss_weights or {})
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.val_ransac_iterations = val_ransac_iterations
        self.calibrate_neighbors = calibrate_neighbors
        self.preset_name = name
        self.run_config: dict[str, Any] | None = None
        self.last_validated_step = -1

    @property
    def is_trainable(self) -> bool:
        return any(p.requires_grad for p in self.parameters())

    def weighted_loss(self, terms: dict[str, Tensor]) -> Tensor | None:
        """The sum of lambda_k * term_k; None without terms."""
        missing = sorted(set(terms) - set(self.loss_weights))
        if missing:
            raise KeyError(f"model.loss_weights has no lambda for loss term(s) {', '.join(missing)}")
        if not terms:
            return None
        return sum(self.loss_weights[name] * value for name, value in terms.items())

    def _solve_pose(self, step_matching, batch: PairBatch, stage: str) -> PoseEstimate:
        iterations = self.val_ransac_iterations if stage == "val" else None
        return self.pose_solver(
            step_matching.detach(), batch.intrinsics, batch.batch_size, iterations=iterations
        )

    def model_step(self, batch: PairBatch, stage: str) -> StepOutput:
        """The shared step. The RANSAC pose is solved outside training only."""
        img_feats = self.image_backbone(batch.image)
        pcd_feats = self.point_backbone(batch.points, batch.lengths)
        matching = self.refinement(self.matching(batch, img_feats, pcd_feats), batch)
        hinge = self.hinge(matching.correspondences, batch)
        terms = {**matching.losses, **hinge.losses}
        if stage == "train":
            terms.update(self.distillation(batch, img_feats, hinge))
        loss = self.weighted_loss(terms)
        if stage == "train":
            return StepOutput(batch, matching, _no_pose(batch), loss, terms)
        pose = self._solve_pose(hinge.correspondences, batch, stage)
        extra = {hinge.pose.source: hinge.pose} if hinge.pose is not None else {}
        return StepOutput(batch, matching, pose, loss, terms, extra)

    def _log_losses(self, output: StepOutput, stage: str) -> None:
        size = output.batch.batch_size
        for name, value in output.loss_terms.items():
            self.log(f"{stage}/{name}", value.detach(), batch_size=size)
        for name, value in output.matching.diagnostics.items():
            if not torch.isnan(value):
                self.log(f"{stage}/{name}", value.detach(), batch_size=size)
        if output.loss is not None:
            self.log(f"{stage}/loss", output.loss.detach(), batch_size=size, prog_bar=stage == "train")

    def forward(self, batch: PairBatch) -> StepOutput:
        return self.model_step(batch, "test")

    def training_step(self, batch: PairBatch, batch_idx: int) -> Tensor:
        output = self.model_step(batch, "train")
        if output.loss is None:
            raise RuntimeError(f"model {self.preset_name!r} emits no loss terms: nothing to train")
        self._log_losses(output, "train")
        return output.loss

    def validation_step(self, batch: PairBatch, batch_idx: int) -> StepOutput:
        output = self.model_step(batch, "val")
        self._log_losses(output, "val")
        return output

    def test_step(self, batch: PairBatch, batch_idx: int) -> StepOutput:
        output = self.model_step(batch, "test")
        self._log_losses(output, "test")
        return output

    def transfer_batch_to_device(self, batch: PairBatch, device: torch.device, dataloader_idx: int) -> PairBatch:
        return batch.to(device)

    def configure_optimizers(self) -> Any:
        if self.optimizer_factory is None:
            raise RuntimeError(f"model {self.preset_name!r} has no optimizer configured (model.optimizer)")
        optimizer = self.optimizer_factory(params=[p for p in self.parameters() if p.requires_grad])
        if self.scheduler_factory is None:
            return optimizer
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": self.scheduler_factory(optimizer=optimizer), "interval": "epoch"}}

    def on_validation_epoch_end(self) -> None:
        if not self.trainer.sanity_checking:
            self.last_validated_step = self.global_step

    def on_fit_start(self) -> None:
        calibrate = getattr(self.point_backbone, "calibrate", None)
        if not (self.calibrate_neighbors and calibrate is not None and self.global_step == 0):
            return
        dataset = self.trainer.datamodule.dataset("train")
        limits = calibrate(dataset.points_iter(limit=200))
        log.info("point backbone neighbour caps calibrated on the training clouds: %s", limits)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.run_config is not None:
            checkpoint[CONFIG_KEY] = self.run_config


def _no_pose(batch: PairBatch) -> PoseEstimate:
    eye = torch.eye(4, dtype=batch.cloud_to_image.dtype, device=batch.cloud_to_image.device)
    return PoseEstimate(
        transform=eye.expand(batch.batch_size, 4, 4).clone(),
        success=torch.zeros(batch.batch_size, dtype=torch.bool, device=eye.device),
        source="none",
    )
