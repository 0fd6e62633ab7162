"""The thin LightningModule: it composes the built stages and runs one shared step."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from torch import Tensor

from dmm_align.checkpoints import CONFIG_KEY, CONFIG_VERSION, CONFIG_VERSION_KEY, checkpoint_version, migrate_state_dict
from dmm_align.models.base import (
    CoarseStage,
    Extraction,
    FineStage,
    Geometry,
    Hinge,
    HingeInput,
    ImageBackbone,
    PointBackbone,
    Refinement,
    Teacher,
    TeacherInput,
)
from dmm_align.models.features import PairFeatures, PyramidRecipe
from dmm_align.models.loop import Coupling, FullCoupling, LoopRound, LoopSettings
from dmm_align.models.matching.coarse import CoarseMatches
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.models.pose_solvers import PoseSolver
from dmm_align.profiling import stage_range
from dmm_align.types import GeometricState, PairBatch, PoseEstimate, StepOutput

__all__ = ["RegistrationModule", "CONFIG_KEY"]

log = logging.getLogger(__name__)


class RegistrationModule(L.LightningModule):
    """The DMM-Align step as its stages: encode -> coarse -> fine -> the loop (extract -> hinge -> geometry,
    then refine -> extract -> hinge -> geometry for ``loop.iterations`` rounds) -> teacher (training) ->
    pose (evaluation).

    Args:
        image_backbone, point_backbone: the encode stage.
        coarse: patch pairs, their ground truth and the coarse loss.
        fine: the soft local assignment inside the patch pairs.
        extraction: the assignment -> weighted correspondences.
        refinement: the assignment + the geometric state -> a refined assignment (rounds 1..L).
        hinge: the correspondences -> a pose (and its losses).
        geometry: a pose -> the geometric state.
        teacher: the training-time teacher (losses only; gone at inference).
        pose_solver: the evaluation pose solver (PnP-RANSAC).
        loop: the loop's settings; ``loop.iterations`` = L refinement rounds (0: open loop).
        coupling: which state the refinement and which pose the teacher read (default: full coupling).
        loss_weights: lambda per named loss term; every term a stage emits must have one.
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
        coarse: CoarseStage,
        fine: FineStage,
        extraction: Extraction,
        refinement: Refinement,
        hinge: Hinge,
        geometry: Geometry,
        teacher: Teacher,
        pose_solver: PoseSolver,
        loop: LoopSettings | None = None,
        coupling: Coupling | None = None,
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
        self.coarse = coarse
        self.fine = fine
        self.extraction = extraction
        self.refinement = refinement
        self.hinge = hinge
        self.geometry = geometry
        self.teacher = teacher
        self.pose_solver = pose_solver
        self.loop = loop or LoopSettings()
        self.coupling = coupling if coupling is not None else FullCoupling()
        self.loss_weights = dict(loss_weights or {})
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.val_ransac_iterations = val_ransac_iterations
        self.calibrate_neighbors = calibrate_neighbors
        self.preset_name = name
        self.run_config: dict[str, Any] | None = None
        self.last_validated_step = -1
        self.initialized_from: str | None = None
        # the training steps behind weights loaded from a checkpoint (its global_step); None while training
        self.trained_steps: int | None = None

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

    # ------------------------------------------------------------------------------------------------------
    # the step

    def model_step(self, batch: PairBatch, stage: str) -> StepOutput:
        """The shared step, as its stages. Training solves no evaluation pose; evaluation runs no teacher.

        Raises:
            RuntimeError: when ``stage`` disagrees with the module's mode (the stages branch on
                ``self.training``: a "test" step in train mode would sample GT patch pairs).
        """
        training = stage == "train"
        if training != self.training:
            mode = "train" if self.training else "eval"
            raise RuntimeError(f"model_step(stage={stage!r}) on a module in {mode} mode: call .train() or .eval() first")
        feats = self.encode(batch)                                             # 1. image and point features
        with stage_range("coarse"):
            coarse = self.coarse(batch, feats)                                 # 2. patch pairs, coarse loss
        with stage_range("fine"):
            assignment = self.fine(batch, feats, coarse)                       # 3. soft local assignment
        rounds = self.close_loop(batch, feats, assignment, training)           # 4-5. extract, hinge, geometry; refine
        teacher_terms = self.distil(batch, feats, rounds[-1]) if training else {}  # 6. teacher (training)
        pose = None if training else self.solve_pose(rounds[-1], batch, stage)     # 7. evaluated pose
        return self._output(batch, coarse, rounds, pose, teacher_terms)

    def encode(self, batch: PairBatch) -> PairFeatures:
        """Stage 1: both sides' features."""
        with stage_range("encode.image"):
            img = self.image_backbone(batch.image)
        with stage_range("encode.points"):
            pyramid = batch.pcd_pyramid
            if pyramid is not None and pyramid.recipe != self.point_backbone.pyramid_recipe():
                pyramid = None  # built with other neighbour caps (or another encoder's recipe): built again here
            pcd = self.point_backbone(batch.points, batch.lengths, pyramid)
        return PairFeatures(img, pcd)

    def pyramid_recipe(self) -> PyramidRecipe | None:
        """The point encoder's graph recipe, for a data loader that builds the graph (``data.pyramid_in_loader``)."""
        return self.point_backbone.pyramid_recipe()

    def close_loop(
        self, batch: PairBatch, feats: PairFeatures, assignment: LocalAssignment | None, training: bool
    ) -> tuple[LoopRound, ...]:
        """Stages 4-5: round 0 on the fine assignment, then ``loop.iterations`` refinement rounds, each on the
        previous round's geometric state."""
        teacher_reads_pose = training and self.teacher.needs_state
        rounds = [self._round(0, batch, feats, assignment, None, self.loop.iterations > 0 or teacher_reads_pose)]
        for index in range(1, self.loop.iterations + 1):
            with stage_range("refine"):
                refined = self.refinement(assignment, self.coupling.refinement_state(rounds), batch, feats)
            assignment = refined.assignment
            needed = index < self.loop.iterations or teacher_reads_pose
            rounds.append(self._round(index, batch, feats, assignment, rounds[-1], needed, refined.losses))
        return tuple(rounds)

    def _round(
        self,
        index: int,
        batch: PairBatch,
        feats: PairFeatures,
        assignment: LocalAssignment | None,
        previous: LoopRound | None,
        pose_needed: bool,
        losses: dict[str, Tensor] | None = None,
    ) -> LoopRound:
        """extract -> hinge -> geometry; the state is rendered only when a later stage reads it."""
        with stage_range("extract"):
            correspondences = self.extraction(assignment, batch)
        initial = None if previous is None else previous.hinge.pose
        with stage_range("hinge"):
            hinge = self.hinge(HingeInput(batch, feats, assignment, correspondences, initial, pose_needed, self.global_step))
        state = None
        if pose_needed and hinge.pose is not None:
            with stage_range("geometry"):
                state = self.geometry(hinge.pose, batch, assignment)
        return LoopRound(index, assignment, correspondences, hinge, state, dict(losses or {}))

    def distil(self, batch: PairBatch, feats: PairFeatures, final: LoopRound) -> dict[str, Tensor]:
        """Stage 6: the teacher's loss terms, with the final pose's and the GT pose's geometric states."""
        gt_state: GeometricState | None = None
        if self.teacher.needs_state:
            gt_pose = PoseEstimate(batch.cloud_to_image, torch.ones(batch.batch_size, dtype=torch.bool,
                                                                     device=batch.cloud_to_image.device), "gt")
            with stage_range("geometry"):
                gt_state = self.geometry(gt_pose, batch, final.assignment)
        pose, state = self.coupling.teacher_view(final.hinge.pose, final.state)
        with stage_range("teacher"):
            inputs = TeacherInput(batch, feats, final.assignment, pose, state, gt_state, self.global_step)
            return self.teacher(inputs).losses

    def solve_pose(self, final: LoopRound, batch: PairBatch, stage: str) -> PoseEstimate:
        """Stage 7: the protocol's PnP-RANSAC on the final correspondences (cheaper during validation)."""
        iterations = self.val_ransac_iterations if stage == "val" else None
        with stage_range("pose"):
            return self.pose_solver(
                final.hinge.correspondences.detach(), batch.intrinsics, batch.batch_size, iterations=iterations
            )

    def _output(
        self,
        batch: PairBatch,
        coarse: CoarseMatches | None,
        rounds: tuple[LoopRound, ...],
        pose: PoseEstimate | None,
        teacher_terms: dict[str, Tensor],
    ) -> StepOutput:
        """Gathers the stages' loss terms (every round's refinement and hinge losses, summed) and diagnostics."""
        final = rounds[-1]
        assignment = final.assignment
        terms: dict[str, Tensor] = {}
        if coarse is not None:
            terms.update(coarse.losses)
        if rounds[0].assignment is not None:
            terms.update(rounds[0].assignment.losses)
        for loop_round in rounds:
            for name, value in {**loop_round.losses, **loop_round.hinge.losses}.items():
                terms[name] = terms[name] + value if name in terms else value
        terms.update(teacher_terms)
        with stage_range("losses"):
            loss = self.weighted_loss(terms)
        diagnostics = {} if rounds[0].assignment is None else dict(rounds[0].assignment.diagnostics)
        extra = {}
        if final.hinge.pose is not None and final.hinge.pose.source != "ransac":
            extra[final.hinge.pose.source] = final.hinge.pose
        patch_pairs = assignment.patch_pairs if assignment is not None else (None if coarse is None else coarse.pairs)
        return StepOutput(batch, coarse, assignment, rounds, patch_pairs, pose, loss, terms, diagnostics, extra)

    # ------------------------------------------------------------------------------------------------------
    # Lightning hooks

    def _log_losses(self, output: StepOutput, stage: str) -> None:
        size = output.batch.batch_size
        for name, value in output.loss_terms.items():
            self.log(f"{stage}/{name}", value.detach(), batch_size=size)
        for name, value in output.diagnostics.items():
            if not torch.isnan(value):
                self.log(f"{stage}/{name}", value.detach(), batch_size=size)
        if output.loss is not None:
            self.log(f"{stage}/loss", output.loss.detach(), batch_size=size, prog_bar=stage == "train")

    def forward(self, batch: PairBatch) -> StepOutput:
        return self.model_step(batch, "test")

    def training_step(self, batch: PairBatch, batch_idx: int) -> Tensor:
        """The step's weighted loss. It is kept (detached) as :attr:`last_train_loss` for the numerical guard
        (:class:`dmm_align.numerics.NumericalGuard`), which skips the optimizer step when it is not finite."""
        output = self.model_step(batch, "train")
        if output.loss is None:
            raise RuntimeError(f"model {self.preset_name!r} emits no loss terms: nothing to train")
        self.last_train_loss = output.loss.detach()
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
        # a run resumed from a checkpoint has its calibrated caps in the checkpoint (Lightning restores the
        # step counter only after this hook, so global_step is still 0 here)
        # and a fine-tuned one has them from the checkpoint it started from
        resuming = self.trainer.ckpt_path is not None or self.initialized_from is not None
        if not (self.calibrate_neighbors and calibrate is not None and self.global_step == 0 and not resuming):
            return
        dataset = self.trainer.datamodule.dataset("train")
        limits = calibrate(dataset.points_iter(limit=200))
        log.info("point backbone neighbour caps calibrated on the training clouds: %s", limits)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[CONFIG_VERSION_KEY] = CONFIG_VERSION
        if self.run_config is not None:
            checkpoint[CONFIG_KEY] = self.run_config

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A resumed run of an older layout: its weights under the current parameter names (Lightning loads
        ``checkpoint["state_dict"]`` after this hook)."""
        version = checkpoint_version(checkpoint)
        if version < CONFIG_VERSION:
            checkpoint["state_dict"] = migrate_state_dict(checkpoint["state_dict"], version)
            checkpoint[CONFIG_VERSION_KEY] = CONFIG_VERSION
