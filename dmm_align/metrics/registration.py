"""Per-pair registration metrics, as 2D3D-MATR's ``eval.py`` defines them (see notes/anchors.md).

- IR: fraction of a pair's correspondences whose 3D residual ``|| T_gt p - backproject(q, depth(q)) ||`` is
  below ``inlier_m``; the pixel is lifted with the query's own depth at its nearest pixel. Pixels without a
  valid depth (0, non-finite or over ``max_depth``) count as outliers by default (as the reference
  ``eval.py``); ``mask_invalid=True`` leaves them out (as its training-time evaluator). A pair with no
  correspondence to judge has IR 0.
- FMR: the pair's IR >= ``fmr_ratio``.
- RR: ``RMSE = sqrt(mean_i || T_gt p_i - T_est p_i ||^2) < rmse_m`` over all input cloud points, in the cloud
  frame. A failed pose is evaluated as the identity for RMSE/RRE/RTE and never counts as registered.
- PIR: precision of the pair's predicted patch pairs (mean of ``PatchPairs.is_inlier``); None for matchers
  without patches, 0 when a matcher with patches predicted none for the pair.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from dmm_align.geometry.camera import backproject, sample_depth
from dmm_align.geometry.se3 import apply_transform, rotation_error_deg, translation_error
from dmm_align.types import Correspondences, PatchPairs, StepOutput

__all__ = [
    "Thresholds",
    "THRESHOLD_PRESETS",
    "get_thresholds",
    "preset_name",
    "PairMetrics",
    "correspondence_residuals",
    "inlier_ratio",
    "registration_rmse",
    "patch_inlier_ratio",
    "evaluate_pair",
    "evaluate_step",
]


@dataclass(frozen=True)
class Thresholds:
    """Protocol thresholds.

    Attributes:
        inlier_m: a correspondence is an inlier when its 3D residual is below this (metres).
        fmr_ratio: a pair counts for FMR when its IR is at least this.
        rmse_m: a pair is registered when its RMSE is below this (metres).
    """

    inlier_m: float
    fmr_ratio: float
    rmse_m: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


THRESHOLD_PRESETS: dict[str, Thresholds] = {
    "matr": Thresholds(inlier_m=0.05, fmr_ratio=0.1, rmse_m=0.1),  # 2D3D-MATR, 7-Scenes and RGB-D V2
    "diff2i2p": Thresholds(inlier_m=0.025, fmr_ratio=0.25, rmse_m=0.03),  # Diff2I2P's RGB-D config
}


def get_thresholds(thresholds: str | Thresholds | Mapping[str, float]) -> Thresholds:
    """Resolves a preset name, a mapping ``{inlier_m, fmr_ratio, rmse_m}`` or a :class:`Thresholds`."""
    if isinstance(thresholds, Thresholds):
        return thresholds
    if isinstance(thresholds, str):
        if thresholds not in THRESHOLD_PRESETS:
            raise KeyError(
                f"unknown threshold preset {thresholds!r}; presets: {', '.join(sorted(THRESHOLD_PRESETS))}"
            )
        return THRESHOLD_PRESETS[thresholds]
    return Thresholds(**{key: float(value) for key, value in dict(thresholds).items()})


def preset_name(thresholds: Thresholds) -> str | None:
    """The name of the preset equal to ``thresholds``, None for custom values."""
    for name, preset in THRESHOLD_PRESETS.items():
        if preset == thresholds:
            return name
    return None


@dataclass(frozen=True)
class PairMetrics:
    """Metrics of one image / cloud pair.

    Attributes:
        scene: scene name.
        pair_id: pair id.
        ir: inlier ratio in [0, 1].
        fmr_hit: ir >= fmr_ratio.
        rr_hit: the pose succeeded and rmse < rmse_m.
        rmse: registration RMSE in metres (identity pose when the solver failed).
        rre_deg: relative rotation error in degrees.
        rte_m: relative translation error in metres.
        pir: patch inlier ratio in [0, 1], None for matchers without patches.
        num_correspondences: correspondences the matcher predicted for the pair.
        pose_success: whether the pose solver returned a pose.
        num_patch_pairs: patch pairs the matcher predicted for the pair; None for matchers without patches
            (last and defaulted, so pairs built before it was recorded still construct).
    """

    scene: str
    pair_id: str
    ir: float
    fmr_hit: bool
    rr_hit: bool
    rmse: float
    rre_deg: float
    rte_m: float
    pir: float | None
    num_correspondences: int
    pose_success: bool
    num_patch_pairs: int | None = None


def correspondence_residuals(
    correspondences: Correspondences,
    depth: Tensor,
    intrinsics: Tensor,
    cloud_to_image: Tensor,
    max_depth: float = 6.0,
) -> tuple[Tensor, Tensor]:
    """3D residuals of one pair's correspondences under the ground-truth pose.

    Args:
        correspondences: the K correspondences of one pair (pixels at the original resolution).
        depth: (H, W) query depth in metres at the original resolution, 0 = invalid.
        intrinsics: (3, 3) at the original resolution.
        cloud_to_image: (4, 4) ground-truth cloud-to-camera transform.
        max_depth: depths above this are invalid (the reference drops depths over 6 m).

    Returns:
        residual: (K,) float64 ``|| T_gt p - backproject(q, depth at the nearest pixel of q) ||`` in metres;
            inf where the depth is invalid.
        valid: (K,) bool, the pixel has a valid depth (finite, > 0 and <= max_depth; 0 outside the image).

    Example:
        >>> K = torch.tensor([[50.0, 0, 2], [0, 50.0, 2], [0, 0, 1]])
        >>> depth = torch.full((5, 5), 2.0)
        >>> pixel = torch.tensor([[2.0, 2.0]])
        >>> point = torch.tensor([[0.0, 0.0, 2.0]])
        >>> corr = Correspondences(pixel, point, torch.ones(1), torch.zeros(1, dtype=torch.long))
        >>> correspondence_residuals(corr, depth, K, torch.eye(4))
        (tensor([0.], dtype=torch.float64), tensor([True]))
    """
    pixels = correspondences.pixels.detach().to(torch.float64)  # evaluated in float64
    lookup = sample_depth(depth.detach(), pixels).to(pixels)
    valid = torch.isfinite(lookup) & (lookup > 0) & (lookup <= max_depth)
    lookup = torch.where(valid, lookup, torch.zeros_like(lookup))
    lifted = backproject(pixels, lookup, intrinsics.detach().to(pixels))
    target = apply_transform(correspondences.points.detach().to(pixels), cloud_to_image.detach().to(pixels))
    residual = torch.linalg.norm(target - lifted, dim=-1)
    residual = torch.where(valid, residual, torch.full_like(residual, float("inf")))
    return residual, valid


def inlier_ratio(residual: Tensor, valid: Tensor, threshold: float, mask_invalid: bool = False) -> float:
    """Fraction of correspondences with ``residual < threshold``.

    Args:
        residual: (K,) residuals in metres.
        valid: (K,) bool, whether the residual could be judged (valid depth).
        threshold: inlier threshold in metres.
        mask_invalid: leave invalid correspondences out instead of counting them as outliers.

    Returns:
        IR in [0, 1]; 0.0 when there is nothing to judge (a counted failure).
    """
    inlier = valid & (residual < threshold)
    count = int(valid.sum()) if mask_invalid else int(residual.shape[0])
    if count == 0:
        return 0.0
    return float(inlier.sum()) / count


def registration_rmse(points: Tensor, estimate: Tensor | None, reference: Tensor) -> float:
    """``sqrt(mean_i || T_gt p_i - T_est p_i ||^2)`` over all points (float64).

    Args:
        points: (N, 3) the input cloud, in the cloud frame.
        estimate: (4, 4) estimated cloud-to-image transform; None (failed pose) is taken as the identity.
        reference: (4, 4) ground-truth transform.

    Returns:
        RMSE in metres; inf for an empty cloud.
    """
    if points.shape[0] == 0:
        return float("inf")
    points = points.detach().to(torch.float64)
    reference = reference.detach().to(points)
    if estimate is None:
        estimate = torch.eye(4, dtype=points.dtype, device=points.device)
    estimate = estimate.detach().to(points)
    difference = apply_transform(points, reference) - apply_transform(points, estimate)
    return float(torch.sqrt((difference * difference).sum(-1).mean()))


def patch_inlier_ratio(patch_pairs: PatchPairs | None, index: int) -> float | None:
    """Precision of sample ``index``'s predicted patch pairs; None without patches or ``is_inlier``."""
    if patch_pairs is None or patch_pairs.is_inlier is None:
        return None
    return _precision(patch_pairs.is_inlier[patch_pairs.batch_index == index])


def _precision(is_inlier: Tensor) -> float:
    """Mean of a (P,) bool tensor; 0.0 when empty."""
    if is_inlier.numel() == 0:
        return 0.0
    return float(is_inlier.detach().to(torch.float64).mean())


def evaluate_pair(
    correspondences: Correspondences,
    depth: Tensor,
    intrinsics: Tensor,
    cloud_to_image: Tensor,
    points: Tensor,
    estimate: Tensor | None,
    thresholds: Thresholds = THRESHOLD_PRESETS["matr"],
    *,
    patch_is_inlier: Tensor | None = None,
    mask_invalid: bool = False,
    max_depth: float = 6.0,
    scene: str = "",
    pair_id: str = "",
    num_patch_pairs: int | None = None,
) -> PairMetrics:
    """All metrics of one pair.

    Args:
        correspondences: the pair's predicted correspondences.
        depth: (H, W) query depth in metres (original resolution).
        intrinsics: (3, 3).
        cloud_to_image: (4, 4) ground truth.
        points: (N, 3) the input cloud in the cloud frame (for RMSE).
        estimate: (4, 4) estimated pose, None when the solver failed.
        thresholds: protocol thresholds.
        patch_is_inlier: (P,) ``is_inlier`` of the pair's predicted patch pairs; None without patches.
        mask_invalid: see :func:`inlier_ratio`.
        max_depth: see :func:`correspondence_residuals`.
        scene: scene name.
        pair_id: pair id.
        num_patch_pairs: the pair's predicted patch pairs; None: the length of ``patch_is_inlier`` when
            given, else unknown (no patches).
    """
    if num_patch_pairs is None and patch_is_inlier is not None:
        num_patch_pairs = int(patch_is_inlier.numel())
    with torch.no_grad():
        correspondences = correspondences.detach()
        residual, valid = correspondence_residuals(
            correspondences, depth, intrinsics, cloud_to_image, max_depth
        )
        ir = inlier_ratio(residual, valid, thresholds.inlier_m, mask_invalid)
        rmse = registration_rmse(points, estimate, cloud_to_image)
        reference = cloud_to_image.detach().to(torch.float64)
        identity = torch.eye(4, dtype=reference.dtype, device=reference.device)
        pose = identity if estimate is None else estimate.detach().to(reference)
        rre = float(rotation_error_deg(pose, reference))
        rte = float(translation_error(pose, reference))
        pir = None if patch_is_inlier is None else _precision(patch_is_inlier)
    success = estimate is not None
    return PairMetrics(
        scene=scene,
        pair_id=pair_id,
        ir=ir,
        fmr_hit=ir >= thresholds.fmr_ratio,
        rr_hit=success and rmse < thresholds.rmse_m,
        rmse=rmse,
        rre_deg=rre,
        rte_m=rte,
        pir=pir,
        num_correspondences=len(correspondences),
        pose_success=success,
        num_patch_pairs=num_patch_pairs,
    )


def evaluate_step(
    step: StepOutput,
    thresholds: Thresholds = THRESHOLD_PRESETS["matr"],
    mask_invalid: bool = False,
    max_depth: float = 6.0,
) -> list[PairMetrics]:
    """Metrics of every pair of a step: ``step.correspondences`` (the ones the pose was solved from)
    against ``step.batch``, with ``step.pose`` as the estimate and ``step.patch_pairs`` for PIR.

    Raises:
        ValueError: when the batch has no ground truth or the step no evaluated pose.
    """
    batch, pose = step.batch, step.pose
    if not batch.has_ground_truth:
        raise ValueError("registration metrics need query depth and GT poses in the batch")
    if pose is None:
        raise ValueError("registration metrics need an evaluated pose (a training step solves none)")
    patch_pairs = step.patch_pairs
    correspondences = step.correspondences
    results = []
    for b in range(batch.batch_size):
        is_inlier, num_patch_pairs = None, None
        if patch_pairs is not None:
            of_sample = patch_pairs.batch_index == b  # (P,)
            # counted even without is_inlier: a matcher with patches but no patch GT still has a count
            num_patch_pairs = int(of_sample.sum())
            if patch_pairs.is_inlier is not None:
                is_inlier = patch_pairs.is_inlier[of_sample]  # (P_b,)
        estimate = pose.transform[b] if bool(pose.success[b]) else None
        results.append(
            evaluate_pair(
                correspondences.of_sample(b),
                batch.depth[b],
                batch.intrinsics[b],
                batch.cloud_to_image[b],
                batch.points_of(b),
                estimate,
                thresholds,
                patch_is_inlier=is_inlier,
                mask_invalid=mask_invalid,
                max_depth=max_depth,
                scene=batch.scene[b],
                pair_id=batch.pair_id[b],
                num_patch_pairs=num_patch_pairs,
            )
        )
    return results
