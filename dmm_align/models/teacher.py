"""The geometry-conditioned teacher (paper Sec. 3.5, Table 6): pose-induced geometry distilled into the
image features during training; gone at inference.

The student's latent is ``z = norm(proj(F_c))``: the coarse image feature map through a 1x1 projection to a
few channels, normalized per sample and channel over the pixels (instance norm without affine), so that it
can neither shrink to nothing nor lose its spatial variance. The teacher ``eps_phi(z_t, G, t)`` is a small
residual convolutional network with FiLM time conditioning and the geometry bundle ``G`` concatenated to
its input. ``G`` at the latent's resolution (:func:`geometry_bundle`): ``D`` the cloud's dense depth under the
pose (:func:`dmm_align.geometry.densify.densify_depth`, differentiable in the pose), ``V`` its coverage (a
soft visibility), ``R`` the reprojection residual of each pixel's best candidate under the pose, ``C`` each
pixel's matching confidence (mass off the dustbin), and, for the uncertainty-aware mask, ``U`` = 1 minus the
normalized entropy of each pixel's local row.

The training split (which avoids the collapse of a jointly trained teacher and student, where the student
makes z easy to denoise):

- ``teacher`` term: the teacher learns to denoise the *detached* z conditioned on G of the *GT* pose (eps MSE);
  only the teacher's weights learn from it.
- ``distill`` term, after ``warmup_steps`` (a random teacher's gradient is noise): with G of the *estimated*
  pose, the student receives the score-distillation gradient ``w(t) m (eps_hat - eps)`` on z through a
  stop-gradient target, ``1/2 |z - sg(z - w m (eps_hat - eps))|^2``; and, where the pose carries a gradient
  (coupling ``full``), the teacher's denoising error under the estimated pose's G,
  ``w m |eps_phi(z_t, G(T), t) - eps|^2`` with the teacher's weights held fixed, reaches the pose through
  the differentiable D, V and R, and from the pose the hinge's inputs: the final round's rows (the matrix
  diffusion's denoiser and the hinge's heads; the diffusion reads the fine rows detached) or, without a
  refinement round, the matcher's weights. With a detached pose (coupling ``uncoupled``) that path is cut,
  so the logged ``distill`` value (which then lacks the pose-path term) is not comparable between the two.

The variants (Table 6 rows) are the classes here: which channels of G the teacher reads, and the mask m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.geometry.densify import densify_depth
from dmm_align.models.base import Teacher, TeacherInput, TeacherOutput
from dmm_align.models.diffusion import NoiseSchedule, timestep_embedding
from dmm_align.models.matching.fine import LocalAssignment
from dmm_align.registry import AXES
from dmm_align.types import GeometricState, PairBatch, PoseEstimate

__all__ = [
    "GeometryBundle",
    "geometry_bundle",
    "TeacherNet",
    "GeometryTeacher",
    "DepthBinaryTeacher",
    "DepthReprojSoftTeacher",
    "BundleSoftTeacher",
    "BundleUncertaintyTeacher",
]


@dataclass(frozen=True)
class GeometryBundle:
    """The pose-induced geometry at the latent's resolution, each (B, 1, h, w).

    Attributes:
        depth: dense depth, divided by ``depth_scale`` (0 where nothing projects).
        visibility: coverage of the projected cloud in [0, 1).
        residual: ``log(1 + r / residual_scale)`` of each pixel's best candidate, 0 where no row lands.
        confidence: each pixel's assignment mass off the dustbin (mean over the rows that land there).
        certainty: 1 - the normalized entropy of each pixel's local row (k candidates + dustbin).
    """

    depth: Tensor
    visibility: Tensor
    residual: Tensor
    confidence: Tensor
    certainty: Tensor


def _row_maps(assignment: LocalAssignment, values: list[Tensor], batch_size: int, image_size: tuple[int, int],
              out_size: tuple[int, int]) -> list[Tensor]:
    """Means of per-row values (each (P, m)) over the rows whose pixel falls in each latent cell: (B, 1, h, w)."""
    height, width = image_size
    out_h, out_w = out_size
    pixels = assignment.pixels.detach()
    col = (pixels[..., 0] * out_w / width).long().clamp(0, out_w - 1)
    row = (pixels[..., 1] * out_h / height).long().clamp(0, out_h - 1)
    flat = (assignment.pair_batch[:, None] * out_h + row) * out_w + col  # (P, m)
    real = assignment.row_mask.to(pixels.dtype)
    count = pixels.new_zeros(batch_size * out_h * out_w).index_add(0, flat.reshape(-1), real.reshape(-1))
    maps = []
    for value in values:
        total = value.new_zeros(batch_size * out_h * out_w).index_add(0, flat.reshape(-1), (value * real).reshape(-1))
        maps.append((total / count.clamp_min(1.0)).reshape(batch_size, 1, out_h, out_w))
    return maps


def geometry_bundle(
    pose: PoseEstimate,
    state: GeometricState,
    batch: PairBatch,
    assignment: LocalAssignment,
    out_size: tuple[int, int],
    depth_scale: float = 4.0,
    residual_scale: float = 8.0,
    tau: float = 0.1,
    sigma_px: float = 1.0,
) -> GeometryBundle:
    """G of ``pose`` (with ``state``, the geometric state of the same pose) at ``out_size``; differentiable in
    the pose through D, V and R. Where the pose failed (``pose.success`` False) every channel is zero."""
    dense = densify_depth(pose.transform, batch.points, batch.lengths, batch.intrinsics, batch.original_size, out_size,
                          tau=tau, sigma_px=sigma_px)
    rows = torch.cat([assignment.topk_weights, assignment.dustbin[..., None]], dim=-1).clamp_min(1e-12)
    rows = rows / rows.sum(-1, keepdim=True)
    entropy = -(rows * rows.log()).sum(-1) / math.log(rows.shape[-1])
    residual = torch.log1p(state.residual[..., 0].clamp(0, 1e4) / residual_scale)
    residual_map, confidence, certainty = _row_maps(
        assignment, [residual, state.confidence, 1.0 - entropy], batch.batch_size, batch.original_size, out_size
    )
    solved = pose.success.to(residual_map.dtype)[:, None, None, None]
    return GeometryBundle(
        depth=dense.depth[:, None] / depth_scale * solved,
        visibility=dense.coverage[:, None] * solved,
        residual=residual_map * solved,
        confidence=confidence.detach() * solved,
        certainty=certainty.detach() * solved,
    )


class _FiLMBlock(nn.Module):
    """conv -> GroupNorm -> FiLM(t) -> SiLU -> conv, residual."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(width, width, 3, padding=1)
        self.norm = nn.GroupNorm(min(8, width), width)
        self.film = nn.Linear(width, 2 * width)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x: Tensor, time: Tensor) -> Tensor:
        scale, shift = self.film(time)[..., None, None].chunk(2, dim=1)
        h = self.norm(self.conv1(x)) * (1 + scale) + shift
        return x + self.conv2(F.silu(h))


class TeacherNet(nn.Module):
    """eps_phi(z_t, G, t): a residual conv net over [z_t, G] with FiLM time conditioning.

    Args:
        latent_dim: z's channels.
        geometry_dim: G's channels.
        width: hidden channels.
        num_blocks: residual blocks.
    """

    def __init__(self, latent_dim: int, geometry_dim: int, width: int = 32, num_blocks: int = 3) -> None:
        super().__init__()
        self.width = width
        self.inp = nn.Conv2d(latent_dim + geometry_dim, width, 3, padding=1)
        self.time = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.blocks = nn.ModuleList(_FiLMBlock(width) for _ in range(num_blocks))
        self.out = nn.Conv2d(width, latent_dim, 3, padding=1)

    def forward(self, noisy: Tensor, geometry: Tensor, t: Tensor, steps: int) -> Tensor:
        """(B, Z, h, w), (B, G, h, w), (B,) -> (B, Z, h, w) predicted noise."""
        time = self.time(timestep_embedding(t, self.width, steps))
        x = self.inp(torch.cat([noisy, geometry], dim=1))
        for block in self.blocks:
            x = block(x, time)
        return self.out(F.silu(x))


class GeometryTeacher(Teacher):
    """The teacher's shared machinery; a subclass says which channels of G it reads and its mask.

    Args:
        feature_dim: the coarse image features' channels (C_c).
        latent_dim: z's channels.
        schedule: the noise schedule of z.
        width, num_blocks: :class:`TeacherNet`'s size.
        warmup_steps: optimizer steps before the distillation term is on (the teacher term trains from the
            start).
        t_min, t_max: the distillation's timesteps are drawn in [t_min, t_max] (SDS avoids the extremes).
        depth_scale, residual_scale, tau, sigma_px: :func:`geometry_bundle`'s settings.
    """

    needs_state = True

    def __init__(
        self,
        feature_dim: int,
        schedule: NoiseSchedule,
        latent_dim: int = 8,
        width: int = 32,
        num_blocks: int = 3,
        warmup_steps: int = 500,
        t_min: int = 20,
        t_max: int = 980,
        depth_scale: float = 4.0,
        residual_scale: float = 8.0,
        tau: float = 0.1,
        sigma_px: float = 1.0,
    ) -> None:
        super().__init__()
        if not 0 < t_min <= t_max <= schedule.steps:
            raise ValueError(f"need 0 < t_min <= t_max <= {schedule.steps}, got {t_min}, {t_max}")
        self.project = nn.Conv2d(feature_dim, latent_dim, 1)
        self.schedule = schedule
        self.net = TeacherNet(latent_dim, self.geometry_channels, width, num_blocks)
        self.warmup_steps = int(warmup_steps)
        self.t_range = (int(t_min), int(t_max))
        self.bundle_settings = {"depth_scale": depth_scale, "residual_scale": residual_scale, "tau": tau,
                                "sigma_px": sigma_px}

    geometry_channels: int = 0

    def channels(self, bundle: GeometryBundle) -> Tensor:
        """(B, geometry_channels, h, w) the channels of G this variant reads."""
        raise NotImplementedError

    def mask(self, bundle: GeometryBundle) -> Tensor:
        """(B, 1, h, w) where the distillation applies, in [0, 1]."""
        raise NotImplementedError

    def latent(self, feats_c: Tensor) -> Tensor:
        """(B, C_c, h, w) -> (B, Z, h, w), zero mean and unit variance over the pixels per sample and channel."""
        return F.instance_norm(self.project(feats_c))

    def forward(self, inputs: TeacherInput) -> TeacherOutput:
        if not self.training:
            return TeacherOutput()
        batch, assignment = inputs.batch, inputs.assignment
        if assignment is None or inputs.gt_state is None or batch.cloud_to_image is None:
            return TeacherOutput()
        z = self.latent(inputs.feats.img.feats_c)
        size = tuple(z.shape[-2:])
        gt_pose = PoseEstimate(batch.cloud_to_image, torch.ones_like(inputs.gt_state.transform[:, 0, 0], dtype=torch.bool), "gt")
        with torch.no_grad():
            gt_bundle = geometry_bundle(gt_pose, inputs.gt_state, batch, assignment, size, **self.bundle_settings)
        losses = {"teacher": self._teacher_loss(z.detach(), self.channels(gt_bundle))}
        if inputs.step >= self.warmup_steps and inputs.pose is not None and inputs.state is not None:
            bundle = geometry_bundle(inputs.pose, inputs.state, batch, assignment, size, **self.bundle_settings)
            losses["distill"] = self._distill_loss(z, bundle)
        return TeacherOutput(losses)

    def _noised(self, z: Tensor, low: int, high: int) -> tuple[Tensor, Tensor, Tensor]:
        t = torch.randint(low, high + 1, (z.shape[0],), device=z.device)
        alpha = self.schedule.alpha_bar(t).to(z.dtype)[:, None, None, None]
        noise = torch.randn_like(z)
        return alpha.sqrt() * z + (1 - alpha).sqrt() * noise, noise, t

    def _teacher_loss(self, z: Tensor, geometry: Tensor) -> Tensor:
        noisy, noise, t = self._noised(z, 1, self.schedule.steps)
        return (self.net(noisy, geometry.detach(), t, self.schedule.steps) - noise).square().mean()

    def _distill_loss(self, z: Tensor, bundle: GeometryBundle) -> Tensor:
        noisy, noise, t = self._noised(z.detach(), *self.t_range)
        geometry = self.channels(bundle)
        mask = self.mask(bundle).detach()
        with torch.no_grad():
            residual = self.net(noisy, geometry.detach(), t, self.schedule.steps) - noise
        # score distillation on the student's latent: gradient mask * (eps_hat - eps) through a fixed target
        target = (z - mask * residual).detach()
        loss = 0.5 * (z - target).square().mean()
        if geometry.requires_grad:
            # the same denoising error, through the estimated pose's geometry, with the teacher held fixed
            frozen = {name: p.detach() for name, p in self.net.named_parameters()}
            eps_hat = torch.func.functional_call(self.net, frozen, (noisy, geometry, t, self.schedule.steps))
            loss = loss + (mask * (eps_hat - noise).square()).mean()
        return loss


@AXES["teacher"].register("depth_binary")
class DepthBinaryTeacher(GeometryTeacher):
    """Table 6's "depth + binary mask": G = D; the distillation applies where the cloud projects."""

    geometry_channels = 1

    def channels(self, bundle: GeometryBundle) -> Tensor:
        return bundle.depth

    def mask(self, bundle: GeometryBundle) -> Tensor:
        return (bundle.visibility > 0.5).to(bundle.visibility.dtype)


@AXES["teacher"].register("depth_reproj_soft")
class DepthReprojSoftTeacher(GeometryTeacher):
    """Table 6's "depth + reprojection + soft mask": G = (D, R); the mask is the soft visibility V."""

    geometry_channels = 2

    def channels(self, bundle: GeometryBundle) -> Tensor:
        return torch.cat([bundle.depth, bundle.residual], dim=1)

    def mask(self, bundle: GeometryBundle) -> Tensor:
        return bundle.visibility


@AXES["teacher"].register("bundle_soft")
class BundleSoftTeacher(GeometryTeacher):
    """Table 6's "full bundle + soft mask": G = (D, V, R, C); the mask is V."""

    geometry_channels = 4

    def channels(self, bundle: GeometryBundle) -> Tensor:
        return torch.cat([bundle.depth, bundle.visibility, bundle.residual, bundle.confidence], dim=1)

    def mask(self, bundle: GeometryBundle) -> Tensor:
        return bundle.visibility


@AXES["teacher"].register("bundle_uncertainty")
class BundleUncertaintyTeacher(BundleSoftTeacher):
    """The full model's teacher: the bundle with an uncertainty-aware soft mask, V times the matching's
    certainty (1 - the normalized entropy of each pixel's local row)."""

    def mask(self, bundle: GeometryBundle) -> Tensor:
        return bundle.visibility * bundle.certainty
