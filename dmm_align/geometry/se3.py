"""SE(3) operations on homogeneous 4x4 transforms.

All functions are pure, batched over leading dimensions and device/dtype agnostic.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "apply_transform",
    "compose",
    "inverse_transform",
    "make_transform",
    "so3_exp",
    "se3_exp",
    "rotation_error_deg",
    "translation_error",
    "rigidity_error",
    "random_rigid_transform",
]


def make_transform(rotation: Tensor, translation: Tensor) -> Tensor:
    """Builds homogeneous transforms.

    Args:
        rotation: (*, 3, 3) rotation matrices.
        translation: (*, 3) translations.

    Returns:
        (*, 4, 4) transforms.
    """
    batch_shape = rotation.shape[:-2]
    transform = torch.zeros(*batch_shape, 4, 4, dtype=rotation.dtype, device=rotation.device)
    transform[..., :3, :3] = rotation
    transform[..., :3, 3] = translation
    transform[..., 3, 3] = 1.0
    return transform


def apply_transform(points: Tensor, transform: Tensor) -> Tensor:
    """Applies rigid transforms to point sets.

    Args:
        points: (*, N, 3) points.
        transform: (*, 4, 4) transforms, broadcastable to the points' batch shape.

    Returns:
        (*, N, 3) transformed points.

    Example:
        >>> T = make_transform(torch.eye(3), torch.tensor([0.0, 0.0, 1.0]))
        >>> apply_transform(torch.zeros(1, 3), T)
        tensor([[0., 0., 1.]])
    """
    rotation = transform[..., :3, :3]
    translation = transform[..., None, :3, 3]
    return points @ rotation.transpose(-1, -2) + translation


def inverse_transform(transform: Tensor) -> Tensor:
    """Inverts rigid transforms in closed form: (*, 4, 4) -> (*, 4, 4)."""
    rotation_t = transform[..., :3, :3].transpose(-1, -2)
    translation = -(rotation_t @ transform[..., :3, 3:4])[..., 0]
    return make_transform(rotation_t, translation)


def compose(first: Tensor, second: Tensor) -> Tensor:
    """Returns ``first @ second``: apply ``second`` then ``first``. (*, 4, 4)."""
    return first @ second


def _skew(vector: Tensor) -> Tensor:
    """(*, 3) -> (*, 3, 3) cross-product matrices."""
    x, y, z = vector.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*vector.shape[:-1], 3, 3)


def so3_exp(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula, differentiable at zero.

    Args:
        axis_angle: (*, 3) rotation vectors (radians).

    Returns:
        (*, 3, 3) rotation matrices.
    """
    theta_sq = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta_sq.clamp_min(1e-12))
    small = theta_sq < 1e-8
    # Taylor expansions near zero keep the gradient finite.
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / theta_sq.clamp_min(1e-12))
    skew = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    return eye + a * skew + b * (skew @ skew)


def se3_exp(twist: Tensor) -> Tensor:
    """Maps (*, 6) twists ``[omega, v]`` to (*, 4, 4) transforms (rotation via Rodrigues, translation ``v``).

    This is the "rotation-then-translation" retraction used by the Gauss-Newton solvers, not the exact
    SE(3) exponential; both agree to first order, which is all an iterative update needs.
    """
    return make_transform(so3_exp(twist[..., :3]), twist[..., 3:])


def rotation_error_deg(estimate: Tensor, reference: Tensor) -> Tensor:
    """Geodesic rotation error in degrees between (*, 4, 4) or (*, 3, 3) transforms -> (*,)."""
    relative = estimate[..., :3, :3].transpose(-1, -2) @ reference[..., :3, :3]
    trace = relative.diagonal(dim1=-2, dim2=-1).sum(-1)
    cosine = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cosine))


def translation_error(estimate: Tensor, reference: Tensor) -> Tensor:
    """Euclidean distance between the translations of (*, 4, 4) transforms -> (*,)."""
    return torch.linalg.norm(estimate[..., :3, 3] - reference[..., :3, 3], dim=-1)


def rigidity_error(transform: Tensor) -> Tensor:
    """How far (*, 4, 4) matrices are from rigid transforms -> (*,).

    The maximum of ``|R^T R - I|``, ``|det R - 1|`` and ``|bottom row - [0, 0, 0, 1]|``; NaN or inf entries
    give ``inf``.
    """
    rotation = transform[..., :3, :3]
    eye = torch.eye(3, dtype=transform.dtype, device=transform.device)
    ortho = (rotation.transpose(-1, -2) @ rotation - eye).abs().amax(dim=(-1, -2))
    det = (torch.linalg.det(rotation) - 1.0).abs()
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=transform.dtype, device=transform.device)
    row = (transform[..., 3, :] - bottom).abs().amax(-1)
    error = torch.maximum(torch.maximum(ortho, det), row)
    finite = torch.isfinite(transform).flatten(-2).all(-1)
    return torch.where(finite, error, torch.full_like(error, math.inf))


def random_rigid_transform(
    max_angle: float,
    translation_sigma: float,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Samples one transform: a rotation about a uniform axis by an angle in [0, max_angle] (radians) and
    a Gaussian translation with the given per-axis sigma (metres). Returns (4, 4)."""
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    axis = axis / axis.norm().clamp_min(1e-12)
    angle = torch.rand(1, generator=generator, dtype=torch.float64) * max_angle
    translation = torch.randn(3, generator=generator, dtype=torch.float64) * translation_sigma
    return make_transform(so3_exp(axis * angle), translation).to(dtype)
