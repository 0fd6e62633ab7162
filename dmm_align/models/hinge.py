"""The differentiable geometric hinge (paper Sec. 3.4, Table 5): residual offsets, weighted DPnP, uncertainty.

Each round's extracted correspondences ``(u_i, x_j, w_ij)`` are corrected by small learned residuals,

    x_j' = x_j + MLP_x(c_ij),   u_i' = u_i + MLP_u(c_ij),   c_ij = [f_i, f_j, x_j, K^-1 u_i],

and solved for the cloud-to-camera pose by :func:`dmm_align.geometry.dpnp.dpnp` with the soft weights of the
assignment (times ``1 / sigma_ij^2`` with a predicted uncertainty), so that the pose loss

    L_pose = ||R - R_gt||_F^2 + ||t - t_gt||^2

reaches the matcher through the weights (and the heads through the offsets and sigma). The pose is the
round's pose of the loop: the next round's geometric state and the teacher are computed from it.

The Table 5 rows are the classes here: ``offset3d`` (MLP_x), ``offset3d_2d`` (MLP_x and MLP_u),
``offset3d_2d_uncertainty`` (both and sigma); ``none`` (PnP-RANSAC, no pose gradient) is
:class:`dmm_align.models.identity.NoHinge`.

Two choices the paper leaves open, and why:

- L_off is a magnitude penalty on the bounded offsets (``x' - x = s_x tanh(.)``, the penalty the mean of
  ``tanh(.)^2``): the offsets correct within a voxel / a few pixels, and only what lowers the pose loss
  should move them away from zero.
- The uncertainty's "log-sigma penalty" is the Gaussian negative log-likelihood of the match's reprojection
  residual under the GT pose, ``r^2 / (2 sigma^2) + log sigma``. A penalty on ``log sigma`` alone has no
  minimum beside the pose loss (the DPnP solution does not change when every sigma is scaled by one
  factor, so the penalty drives all sigmas to zero); the NLL makes ``1 / sigma^2`` an inverse-variance
  weight that is small on outliers. The residual is detached: sigma learns the residual's scale, the offsets
  learn from the pose loss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from dmm_align.geometry.dpnp import DPnPResult, dpnp, initial_pose_ransac, reprojection_residuals
from dmm_align.models.base import Hinge, HingeInput, HingeOutput
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.registry import AXES
from dmm_align.types import Correspondences, PoseEstimate

__all__ = [
    "DPnPHinge",
    "MatchHead",
    "Offset3DHinge",
    "Offset3D2DHinge",
    "UncertainOffsetHinge",
    "PaddedMatches",
    "pad_by_sample",
    "pose_loss",
    "clip_gradient_norm",
]


# ----------------------------------------------------------------------------------------------------------
# per-sample padding and the pose loss


@dataclass(frozen=True)
class PaddedMatches:
    """Packed correspondences laid out per sample for the batched solver (padding has weight 0).

    Attributes:
        pixels: (B, K, 2); points: (B, K, 3); weights: (B, K).
        slot: (N,) long, each packed correspondence's flat index ``b * K + k`` into the padded layout.
    """

    pixels: Tensor
    points: Tensor
    weights: Tensor
    slot: Tensor


def pad_by_sample(pixels: Tensor, points: Tensor, weights: Tensor, batch_index: Tensor, batch_size: int) -> PaddedMatches:
    """(N, .) packed tensors -> (B, K, .) with K the largest sample's count, padding weight 0 (differentiable).

    Example:
        >>> padded = pad_by_sample(torch.ones(3, 2), torch.ones(3, 3), torch.ones(3), torch.tensor([0, 1, 1]), 2)
        >>> padded.weights.tolist()
        [[1.0, 0.0], [1.0, 1.0]]
    """
    counts = torch.bincount(batch_index, minlength=batch_size)
    width = max(int(counts.max()) if counts.numel() else 0, 1)
    order = torch.argsort(batch_index, stable=True)
    starts = counts.cumsum(0) - counts
    rank = torch.empty_like(batch_index)
    rank[order] = torch.arange(batch_index.shape[0], device=batch_index.device) - starts[batch_index[order]]
    slot = batch_index * width + rank

    def scatter(values: Tensor) -> Tensor:
        flat = values.new_zeros((batch_size * width, *values.shape[1:]))
        return flat.index_copy(0, slot, values).reshape(batch_size, width, *values.shape[1:])

    return PaddedMatches(scatter(pixels), scatter(points), scatter(weights), slot)


def pose_loss(transform: Tensor, target: Tensor) -> Tensor:
    """(B,) ``||R - R_gt||_F^2 + ||t - t_gt||^2`` of (B, 4, 4) poses against (B, 4, 4) targets.

    Example:
        >>> pose_loss(torch.eye(4)[None], torch.eye(4)[None]).tolist()
        [0.0]
    """
    rotation = (transform[:, :3, :3] - target[:, :3, :3]).square().flatten(1).sum(1)
    translation = (transform[:, :3, 3] - target[:, :3, 3]).square().sum(1)
    return rotation + translation


class _ClipGradientNorm(torch.autograd.Function):
    """Identity forward; backward rescales each sample's gradient of all inputs together to norm <= max_norm."""

    @staticmethod
    def forward(ctx, max_norm: float, *tensors: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        ctx.max_norm = max_norm
        return tuple(t.view_as(t) for t in tensors)

    @staticmethod
    def backward(ctx, *grads: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        present = [g for g in grads if g is not None]
        if not present:
            return (None, *grads)
        batch = present[0].shape[0]
        squared = sum(g.reshape(batch, -1).square().sum(1) for g in present)
        finite = torch.isfinite(squared)
        scale = (ctx.max_norm / (squared.sqrt() + 1e-12)).clamp(max=1.0)

        def clip(g: Tensor) -> Tensor:
            shape = (batch, *([1] * (g.dim() - 1)))
            # a sample with a non-finite gradient gets none (NaN * 0 would still be NaN)
            return torch.where(finite.reshape(shape), g * scale.reshape(shape), torch.zeros_like(g))

        return (None, *(None if g is None else clip(g) for g in grads))


def clip_gradient_norm(max_norm: float | None, *tensors: Tensor) -> tuple[Tensor, ...]:
    """The tensors unchanged; the gradient that flows back through them is clipped per sample (dim 0) to a
    joint L2 norm of ``max_norm`` (a non-finite gradient becomes zero). None: no clipping.

    Example:
        >>> x = torch.ones(1, 4, requires_grad=True)
        >>> (y,) = clip_gradient_norm(1.0, x)
        >>> (10 * y).sum().backward()
        >>> round(float(x.grad.norm()), 4)
        1.0
    """
    if max_norm is None or not torch.is_grad_enabled() or not any(t.requires_grad for t in tensors):
        return tensors
    return _ClipGradientNorm.apply(float(max_norm), *tensors)


# ----------------------------------------------------------------------------------------------------------
# the per-match heads


class MatchHead(nn.Module):
    """An MLP on each correspondence's context ``c_ij = [f_i, f_j, x_j, K^-1 u_i]`` (2 C + 6 values).

    The last layer starts at zero, so a new head predicts its neutral output (no offset, sigma = sigma_0)
    and the hinge starts as plain weighted DPnP.

    Args:
        feature_dim: C, the fine features' width.
        out_dim: outputs per match.
        hidden_dim: width of the two hidden layers.
    """

    def __init__(self, feature_dim: int, out_dim: int, hidden_dim: int = 64) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(2 * feature_dim + 6, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, out_dim),
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, context: Tensor) -> Tensor:
        """(N, 2 C + 6) -> (N, out_dim)."""
        return self.mlp(context)


def match_context(assignment: LocalAssignment, correspondences: Correspondences, intrinsics: Tensor, detach_features: bool) -> Tensor:
    """(N, 2 C + 6) ``[f_i, f_j, x_j, K^-1 u_i]`` of each correspondence, read at its assignment entry.

    Raises:
        ValueError: when the correspondences do not say which entries they came from.
    """
    if correspondences.entries is None:
        raise ValueError(
            "the hinge's offset / uncertainty heads read each correspondence's features at its assignment entry; "
            "these correspondences have none (model.extraction must be best_per_row)"
        )
    pair, row, col = correspondences.entries.unbind(1)
    img_feats = assignment.img_feats[pair, row]
    pcd_feats = assignment.pcd_feats[pair, col]
    if detach_features:
        img_feats, pcd_feats = img_feats.detach(), pcd_feats.detach()
    pixels = correspondences.pixels.detach()
    homogeneous = torch.cat([pixels, torch.ones_like(pixels[:, :1])], dim=1)
    rays = torch.linalg.solve(intrinsics[correspondences.batch_index], homogeneous[..., None])[..., 0]
    return torch.cat([img_feats, pcd_feats, correspondences.points.detach(), rays], dim=1)


# ----------------------------------------------------------------------------------------------------------
# the hinge


@dataclass(frozen=True)
class _Corrections:
    """What the heads predict for one round's correspondences (each None when the hinge has no such head)."""

    offsets_3d: Tensor | None
    offsets_2d: Tensor | None
    log_sigma: Tensor | None


class DPnPHinge(Hinge):
    """Weighted differentiable PnP on the round's (corrected) correspondences, with the pose loss.

    The subclasses choose the heads (Table 5's rows); this class corrects, weighs, solves and scores. A
    round's pose is solved when a later stage reads it, when the pose loss is on (training, after
    ``pose_warmup_steps``) and always in evaluation, where it is reported beside the protocol's RANSAC pose
    (``StepOutput.extra_poses["dpnp"]``). The initial pose is the previous round's where that one succeeded,
    else PnP-RANSAC on the round's ``init_top`` highest-weight matches (no gradient either way).

    Args:
        offset_3d: the head of the 3D offsets (3 outputs), None for none.
        offset_2d: the head of the 2D offsets (2 outputs), None for none.
        uncertainty: the head of log sigma (1 output), None for none.
        offset_scale_3d: the largest 3D offset per axis (points' units; the voxel size).
        offset_scale_2d: the largest 2D offset per axis (pixels of the original image).
        sigma_0: sigma in pixels of an untrained uncertainty head; log sigma is bounded to
            [log ``sigma_min``, log ``sigma_max``].
        sigma_min, sigma_max: the bounds of sigma in pixels.
        residual_cap: reprojection residuals above this (pixels) count as this in the uncertainty's NLL.
        detach_features: the heads read detached features (their losses do not train the encoders; the
            pose loss reaches the matcher through the weights).
        pose_warmup_steps: training steps before the pose loss is switched on (a pose solved from an
            untrained matcher's weights is noise, and its gradient with it).
        pose_grad_clip: per-sample L2 norm to which the pose loss's gradient is clipped where it enters
            DPnP (pixels, points, weights together), on its own path; None: no clipping.
        iterations, huber, damping: DPnP's Levenberg-Marquardt iterations, Huber threshold (pixels; None for
            least squares) and initial damping.
        init_top, init_iterations, reprojection_error, seed: the RANSAC initialization.
    """

    source = "dpnp"

    def __init__(
        self,
        offset_3d: MatchHead | None = None,
        offset_2d: MatchHead | None = None,
        uncertainty: MatchHead | None = None,
        offset_scale_3d: float = 0.05,
        offset_scale_2d: float = 4.0,
        sigma_0: float = 8.0,
        sigma_min: float = 0.5,
        sigma_max: float = 1000.0,
        residual_cap: float = 1000.0,
        detach_features: bool = True,
        pose_warmup_steps: int = 0,
        pose_grad_clip: float | None = 1.0,
        iterations: int = 10,
        huber: float | None = 8.0,
        damping: float = 1e-3,
        init_top: int = 200,
        init_iterations: int = 1000,
        reprojection_error: float = 8.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.offset_3d = offset_3d
        self.offset_2d = offset_2d
        self.uncertainty = uncertainty
        self.offset_scale_3d = float(offset_scale_3d)
        self.offset_scale_2d = float(offset_scale_2d)
        self.log_sigma_0 = math.log(sigma_0)
        self.log_sigma_bounds = (math.log(sigma_min), math.log(sigma_max))
        self.residual_cap = float(residual_cap)
        self.detach_features = bool(detach_features)
        self.pose_warmup_steps = int(pose_warmup_steps)
        self.pose_grad_clip = pose_grad_clip
        self.iterations = int(iterations)
        self.huber = huber
        self.damping = float(damping)
        self.init_top = int(init_top)
        self.init_iterations = int(init_iterations)
        self.reprojection_error = float(reprojection_error)
        self.seed = int(seed)

    def extra_repr(self) -> str:
        return (
            f"pose_warmup_steps={self.pose_warmup_steps}, pose_grad_clip={self.pose_grad_clip}, "
            f"iterations={self.iterations}, huber={self.huber}"
        )

    def pose_loss_on(self, step: int) -> bool:
        return self.training and step >= self.pose_warmup_steps

    def forward(self, inputs: HingeInput) -> HingeOutput:
        batch = inputs.batch
        corr = inputs.correspondences
        corrections = self._predict(inputs)
        corrected = self._corrected(corr, corrections)
        losses = self._head_losses(inputs, corrected, corrections)
        with_pose_loss = self.pose_loss_on(inputs.step) and batch.cloud_to_image is not None
        if not (inputs.pose_needed or with_pose_loss or not self.training):
            return HingeOutput(corrected, None, corrections.offsets_3d, corrections.offsets_2d,
                               corrections.log_sigma, losses)
        weights = corrected.weights
        if corrections.log_sigma is not None:
            weights = weights * torch.exp(-2.0 * corrections.log_sigma)
        result, init_ok = self._solve(corrected, weights, inputs)
        success = result.success & init_ok
        pose = PoseEstimate(result.transform, success, self.source)
        if with_pose_loss:
            per_sample = pose_loss(result.transform, batch.cloud_to_image.to(result.transform.dtype))
            per_sample = torch.where(success, per_sample, torch.zeros_like(per_sample))
            losses["pose"] = per_sample.sum() / success.sum().clamp(min=1)
        return HingeOutput(corrected, pose, corrections.offsets_3d, corrections.offsets_2d, corrections.log_sigma, losses)

    # --- the heads ---------------------------------------------------------------------------------------

    def _predict(self, inputs: HingeInput) -> _Corrections:
        heads = (self.offset_3d, self.offset_2d, self.uncertainty)
        if all(head is None for head in heads) or len(inputs.correspondences) == 0:
            return _Corrections(None, None, None)
        if inputs.assignment is None:
            raise ValueError("the hinge's heads need the fine stage's local assignment (model.fine: local)")
        context = match_context(inputs.assignment, inputs.correspondences, inputs.batch.intrinsics,
                                self.detach_features)
        offsets_3d = None if self.offset_3d is None else self.offset_scale_3d * torch.tanh(self.offset_3d(context))
        offsets_2d = None if self.offset_2d is None else self.offset_scale_2d * torch.tanh(self.offset_2d(context))
        log_sigma = None
        if self.uncertainty is not None:
            low, high = self.log_sigma_bounds
            log_sigma = (self.log_sigma_0 + self.uncertainty(context)[:, 0]).clamp(low, high)
        return _Corrections(offsets_3d, offsets_2d, log_sigma)

    @staticmethod
    def _corrected(corr: Correspondences, corrections: _Corrections) -> Correspondences:
        pixels = corr.pixels if corrections.offsets_2d is None else corr.pixels + corrections.offsets_2d
        points = corr.points if corrections.offsets_3d is None else corr.points + corrections.offsets_3d
        return Correspondences(pixels, points, corr.weights, corr.batch_index, corr.entries)

    def _head_losses(self, inputs: HingeInput, corrected: Correspondences, corrections: _Corrections) -> dict[str, Tensor]:
        """L_off (training, with an offset head) and the uncertainty's NLL (training with ground truth)."""
        losses: dict[str, Tensor] = {}
        if not self.training:
            return losses
        parts = []
        if self.offset_3d is not None:
            parts.append(self._offset_penalty(corrections.offsets_3d, self.offset_scale_3d, inputs))
        if self.offset_2d is not None:
            parts.append(self._offset_penalty(corrections.offsets_2d, self.offset_scale_2d, inputs))
        if parts:
            losses["offset"] = sum(parts)
        if self.uncertainty is not None and inputs.batch.cloud_to_image is not None:
            losses["sigma"] = self._sigma_nll(inputs, corrected, corrections.log_sigma)
        return losses

    def _offset_penalty(self, offsets: Tensor | None, scale: float, inputs: HingeInput) -> Tensor:
        if offsets is None or offsets.numel() == 0:
            return self._zero(inputs)
        return (offsets / scale).square().sum(1).mean()

    def _sigma_nll(self, inputs: HingeInput, corrected: Correspondences, log_sigma: Tensor | None) -> Tensor:
        """mean over matches of ``r^2 / (2 sigma^2) + log sigma``, r the (capped, detached) residual under the GT pose."""
        if log_sigma is None or log_sigma.numel() == 0:
            return self._zero(inputs)
        batch = inputs.batch
        with torch.no_grad():
            index = corrected.batch_index
            residual = reprojection_residuals(
                batch.cloud_to_image[index], corrected.pixels[:, None], corrected.points[:, None], batch.intrinsics[index]
            )[:, 0].norm(dim=-1)
            residual = torch.nan_to_num(residual, nan=self.residual_cap, posinf=self.residual_cap).clamp(max=self.residual_cap)
        return (0.5 * residual.square() * torch.exp(-2.0 * log_sigma) + log_sigma).mean()

    def _zero(self, inputs: HingeInput) -> Tensor:
        """A zero loss that still belongs to the graph of the heads (DDP finds every parameter used)."""
        return sum(p.sum() * 0.0 for p in self.parameters()) + inputs.correspondences.pixels.new_zeros(())

    # --- the solve ---------------------------------------------------------------------------------------

    def _solve(self, corrected: Correspondences, weights: Tensor, inputs: HingeInput) -> tuple[DPnPResult, Tensor]:
        """DPnP from the warm start; returns its result and whether each sample had an initial pose."""
        batch = inputs.batch
        padded = pad_by_sample(corrected.pixels, corrected.points, weights, corrected.batch_index, batch.batch_size)
        pixels, points, weights_p = clip_gradient_norm(self.pose_grad_clip, padded.pixels, padded.points, padded.weights)
        initial, init_ok = self._initial_pose(padded, inputs)
        result = dpnp(
            pixels, points, weights_p, batch.intrinsics.to(pixels.dtype), initial,
            iterations=self.iterations, huber=self.huber, damping=self.damping,
        )
        return result, init_ok

    def _initial_pose(self, padded: PaddedMatches, inputs: HingeInput) -> tuple[Tensor, Tensor]:
        previous = inputs.initial_pose
        if previous is not None and bool(previous.success.all()):
            return previous.transform.detach(), previous.success
        fallback = None if previous is None else previous.transform.detach()
        transform, success = initial_pose_ransac(
            padded.pixels, padded.points, padded.weights, inputs.batch.intrinsics, top=self.init_top,
            fallback=fallback, reprojection_error=self.reprojection_error,
            ransac_iterations=self.init_iterations, seed=self.seed,
        )
        if previous is not None:
            success = success | previous.success
            transform = torch.where(previous.success[:, None, None], previous.transform.detach(), transform)
        return transform, success


@AXES["hinge"].register("offset3d")
class Offset3DHinge(DPnPHinge):
    """Table 5's "+ 3D offset": MLP_x corrects the points, DPnP solves the pose, L_pose trains the weights.

    Args:
        feature_dim: C, the fine features' width.
        hidden_dim: the heads' hidden width.
        **settings: :class:`DPnPHinge`'s settings.
    """

    def __init__(self, feature_dim: int, hidden_dim: int = 64, **settings) -> None:
        super().__init__(offset_3d=MatchHead(feature_dim, 3, hidden_dim), **settings)


@AXES["hinge"].register("offset3d_2d")
class Offset3D2DHinge(DPnPHinge):
    """Table 5's "+ 3D + 2D offset": MLP_x corrects the points and MLP_u the pixels.

    Args:
        feature_dim: C, the fine features' width.
        hidden_dim: the heads' hidden width.
        **settings: :class:`DPnPHinge`'s settings.
    """

    def __init__(self, feature_dim: int, hidden_dim: int = 64, **settings) -> None:
        super().__init__(
            offset_3d=MatchHead(feature_dim, 3, hidden_dim), offset_2d=MatchHead(feature_dim, 2, hidden_dim), **settings
        )


@AXES["hinge"].register("offset3d_2d_uncertainty")
class UncertainOffsetHinge(DPnPHinge):
    """Table 5's full hinge: both offsets and a per-match uncertainty; DPnP weighs each match w / sigma^2.

    Args:
        feature_dim: C, the fine features' width.
        hidden_dim: the heads' hidden width.
        **settings: :class:`DPnPHinge`'s settings.
    """

    def __init__(self, feature_dim: int, hidden_dim: int = 64, **settings) -> None:
        super().__init__(
            offset_3d=MatchHead(feature_dim, 3, hidden_dim),
            offset_2d=MatchHead(feature_dim, 2, hidden_dim),
            uncertainty=MatchHead(feature_dim, 1, hidden_dim),
            **settings,
        )
