"""DPnP: batched, weighted, differentiable PnP in pure PyTorch.

The pose ``T = [R | t]`` maps cloud points to the camera (cloud-to-camera, as OpenCV's ``rvec, tvec``) and
minimizes the robust weighted reprojection error

    C(T) = 1/2 * sum_k w_k * rho(|| pi(K (R x_k + t)) - u_k ||^2),

with pixels ``u = (x = column, y = row)`` as OpenCV and :func:`dmm_align.geometry.camera.project` use them,
``rho(s) = s`` (least squares) or the Huber loss of the pixel distance (Ceres' form ``rho(s) = s`` for
``s <= delta^2``, else ``2 delta sqrt(s) - delta^2``), solved by Levenberg-Marquardt on left-multiplied se(3)
increments ``T <- se3_exp(xi) @ T`` with the analytic pinhole Jacobian (no autograd inside the loop) and
iteratively reweighted least squares for the Huber weights. At the sizes DPnP runs at (B <= 8, K <= a few
thousand) the time is the count of tensor operations, not their arithmetic, so an iteration forms the
normal equations from the weighted second moments of 11 monomials per match (one matmul, see
``_moment_map``) and the 6x6 systems are batched Cholesky solves.

Gradient by the implicit function theorem (IFT). At the optimum ``T*`` the gradient of ``C`` in the local
twist vanishes, ``F(xi = 0, theta) = sum_k w_k rho'(s_k) J_k^T r_k = 0`` (``theta`` = pixels, points, weights,
intrinsics), so ``d xi* / d theta = -H^{-1} dF/d theta`` with ``H = dF/d xi`` the Hessian of ``C``. The solver
iterates without a graph from the detached initial pose to ``T*`` and then takes ONE undamped Newton step
``xi = -H^{-1} F(0, theta)`` from the detached ``T*`` with autograd on, ``H`` detached and ``F`` carrying the
graph (through the residuals, the Jacobian and the Huber weights). At the optimum the step is ~0, the value
is ``T*``, and the step's derivative is exactly the IFT derivative; nothing of the iterations is
backpropagated (constant memory in the iteration count, no gradient through damping decisions). The step
is applied with the Cayley map, which equals ``se3_exp`` to second order and costs fewer operations.

``H`` is by default the *exact* Hessian of ``C`` (Gauss-Newton ``J^T W J`` plus the residual-curvature term
``sum w rho' r d^2 r`` plus the Huber term ``2 w rho'' (J^T r)(J^T r)^T``), computed analytically. With the
Gauss-Newton ``J^T W J`` alone (``hessian="gauss_newton"``, theseus' ``BackwardMode.IMPLICIT`` and EPro-PnP's
``pose_opt_plus``) the gradient is exact only at zero residual: with pixel noise it is off by a relative
O(residual / focal) in least squares (1e-4 to 1e-3 for 1 px at f = 585, which ``torch.autograd.gradcheck``
detects), and by several percent with Huber, whose ``rho''`` term it drops.

Why not the existing differentiable PnPs (``../shared/notes/anchors.md``): BPnP's backward differentiates
a depth-scaled residual ``S (u - pi)`` while its forward (OpenCV) solved ``u - pi``, exact only at zero
residual, and builds the Hessian from six autograd passes per call; EPro-PnP v1 calls ``torch.solve``,
removed in PyTorch 2; kornia's ``solve_pnp_dlt`` weights the algebraic DLT rows (not the reprojection
error), needs six points and asserts on planar or collinear points.

Degenerate samples never raise and never produce NaN: they come back with ``success`` False, a
:class:`DPnPFailure` code, the initial pose (identity where it is not finite), a zero cost and zero but
finite gradients.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from dmm_align.geometry.se3 import se3_exp  # noqa: F401  (the docstring examples use it)

__all__ = ["DPnPFailure", "DPnPResult", "MIN_MATCHES", "dpnp", "initial_pose_ransac", "reprojection_residuals"]

MIN_MATCHES = 4
"""Fewest matches with weight > 0 (``pnp.MIN_PNP_CORRESPONDENCES``; not imported from there so that importing
DPnP does not import OpenCV, which only :func:`initial_pose_ransac` needs)."""

_MAX_DAMPING = 1e10
_MIN_DAMPING = 1e-10


class DPnPFailure(enum.IntEnum):
    """Why a sample failed (``DPnPResult.failure``); the first that applies is recorded."""

    NONE = 0
    NON_FINITE = 1
    """Non-finite intrinsics, initial pose, weight, or pixel / point of a match with non-zero weight; or
    the solve itself became non-finite."""
    TOO_FEW_MATCHES = 2
    """Fewer than four matches with weight > 0 (including all weights zero)."""
    BEHIND_CAMERA = 3
    """At the solution, fewer than four weighted matches, or less than ``min_front_fraction`` of the
    weight, lie in front of the camera (depth > ``min_depth``)."""
    ILL_CONDITIONED = 4
    """The Gauss-Newton Hessian at the solution is singular or ill-conditioned (e.g. points on a line)."""


@dataclass(frozen=True)
class DPnPResult:
    """Output of :func:`dpnp`.

    Attributes:
        transform: (B, 4, 4) cloud-to-camera poses; the initial pose where ``success`` is False. Carries
            the IFT gradient to pixels, points, weights and intrinsics (zero for failed samples).
        success: (B,) bool.
        converged: (B,) bool, the step fell below ``tolerance`` within the iteration budget (a sample can
            succeed without converging: the budget ran out near the optimum).
        iterations: (B,) long, Levenberg-Marquardt iterations taken (accepted or rejected).
        cost: (B,) ``1/2 sum w rho(|r|^2)`` at the solution in squared pixels, without gradient; 0 where
            ``success`` is False.
        failure: (B,) long :class:`DPnPFailure` codes, 0 (``NONE``) where ``success``.
    """

    transform: Tensor
    success: Tensor
    converged: Tensor
    iterations: Tensor
    cost: Tensor
    failure: Tensor


# ----------------------------------------------------------------------------------------------------------
# residuals and derivatives
#
# Component-major tensors throughout: (B, K) per coordinate and, for the differentiable step, (B, 2, 7, K)
# pixel Jacobian rows with the residual as a seventh row, so that nothing is interleaved and sums over the
# matches are batched matmuls. At the sizes DPnP runs at (B <= 8, K <= a few thousand) the cost is the count
# of tensor operations, not their arithmetic; the code is written to keep that count low.


@dataclass(frozen=True)
class _Terms:
    """Residuals and Jacobians at one pose."""

    augmented: Tensor  # (B, 2, 7, K): rows 0-5 d r_c / d [omega, v], row 6 r_c (c = u, v), pixels
    valid: Tensor  # (B, K) bool, depth > min_depth
    bearing: Tensor  # (B, 2, K) n = (p_x, p_y) / p_z
    inv_depth: Tensor  # (B, K) 1 / p_z, 1 where not valid

    @property
    def residual(self) -> Tensor:
        """(B, 2, K) ``pi - u``."""
        return self.augmented[:, :, 6]

    @property
    def jacobian(self) -> Tensor:
        """(B, 2, 6, K)."""
        return self.augmented[:, :, :6]

    def detach(self) -> _Terms:
        return _Terms(self.augmented.detach(), self.valid, self.bearing.detach(), self.inv_depth.detach())


def _terms(pose: Tensor, points_t: Tensor, offset: Tensor, focal: Tensor, min_depth: float) -> _Terms:
    """Pinhole residuals ``pi(K (R x + t)) - u`` and their analytic Jacobian w.r.t. a left twist at zero.

    A left twist ``[omega, v]`` moves a camera-frame point ``p`` by ``omega x p + v``; with
    ``n = p_xy / p_z``, ``d n_x / d xi = (-n_x n_y, 1 + n_x^2, -n_y, 1/z, 0, -n_x/z)`` and
    ``d n_y / d xi = (-(1 + n_y^2), n_x n_y, n_x, 0, 1/z, -n_y/z)``, and ``pi = F n + c`` with
    ``F = [[fx, s], [0, fy]]``, so one batched ``F @ [dn/dxi | n]`` gives the pixel Jacobian and ``F n``.
    Points at depth <= ``min_depth`` are flagged and evaluated at depth 1, which keeps everything finite.

    Args:
        pose: (B, 3, 4) cloud-to-camera ``[R | t]``.
        points_t: (B, 3, K) cloud points, component-major.
        offset: (B, 2, K) ``c - u`` (principal point minus pixel).
        focal: (B, 2, 2) ``F``.
        min_depth: depth limit.
    """
    cam = torch.baddbmm(pose[:, :, 3:], pose[:, :, :3], points_t)
    depth = cam[:, 2]
    valid = depth > min_depth
    inv_depth = torch.where(valid, depth, torch.ones_like(depth)).reciprocal()
    bearing = cam[:, :2] * inv_depth[:, None]
    nx, ny = bearing.unbind(1)
    neg = -bearing
    neg_x, neg_y = neg.unbind(1)
    neg_scaled_x, neg_scaled_y = (neg * inv_depth[:, None]).unbind(1)
    one = torch.ones_like(nx)
    nxy = nx * ny
    zero = torch.zeros_like(nx)
    rows = torch.stack(
        [
            neg_x * ny, torch.addcmul(one, nx, nx), neg_y, inv_depth, zero, neg_scaled_x, nx,
            torch.addcmul(-one, neg_y, ny), nxy, nx, zero, inv_depth, neg_scaled_y, ny,
        ],
        dim=1,
    )
    batch, count = nx.shape
    augmented = torch.bmm(focal, rows.view(batch, 2, 7 * count)).view(batch, 2, 7, count)
    augmented[:, :, 6] += offset  # in place on the matmul's output, which its backward does not need
    return _Terms(augmented, valid, bearing, inv_depth)


def _robust(squared: Tensor, huber: float | None) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """``rho(s), rho'(s), rho''(s)`` of the squared pixel distance (Huber on the distance, Ceres' form);
    ``rho'`` and ``rho''`` are None for least squares (1 and 0)."""
    if huber is None:
        return squared, None, None
    delta = float(huber)
    outside = squared > delta * delta
    root = torch.where(outside, squared, torch.ones_like(squared)).sqrt()
    rho = torch.where(outside, 2.0 * delta * root - delta * delta, squared)
    first = torch.where(outside, delta / root, torch.ones_like(squared))
    second = torch.where(outside, -0.5 * delta / (root * root * root), torch.zeros_like(squared))
    return rho, first, second


def _normal_matrix(terms: _Terms, irls: Tensor) -> Tensor:
    """``sum_k w_k [J_k | r_k]^T [J_k | r_k]``, (B, 7, 7): ``H = J^T W J`` in ``[:6, :6]``, ``g = J^T W r`` in
    ``[:6, 6]`` and ``r^T W r`` in ``[6, 6]``."""
    batch, _, rows, count = terms.augmented.shape
    flat = terms.augmented.reshape(batch * 2, rows, count)
    weighted = (terms.augmented * irls[:, None, None]).reshape(batch * 2, rows, count)
    return (weighted @ flat.mT).view(batch, 2, rows, rows).sum(1)


def _curvature_hessian(
    terms: _Terms, focal: Tensor, irls: Tensor, per_match_jtr: Tensor, huber_term: Tensor | None
) -> Tensor:
    """What the exact Hessian of ``C`` adds to ``J^T W J`` at a left twist of zero: (B, 6, 6), no gradient.

    With ``alpha_k = w rho' r_k`` (2-vector), ``beta = F^T alpha`` and ``g_k = J_k^T alpha_k`` (the match's
    gradient), the residual curvature ``sum_k sum_c alpha_c d^2 r_c / d xi^2`` has two parts:

    - the perspective division: ``-sum_k (g_k a_k^T + a_k g_k^T)`` with ``a_k = (n_y, -n_x, 0, 0, 0, 1/z)``
      (``Q^T e_z / z`` for ``Q = dq/dxi = [-[q]x, I]``); the ``2 x / z^3`` terms of ``d^2 n`` cancel against
      the ``n`` part of ``dn``;
    - the rotation's second order (``q = R_omega p + v``,
      ``d^2 q / d omega_i d omega_j = 1/2 (E_i E_j + E_j E_i) p``):
      ``1/2 sum_k (m_k b_k^T + b_k m_k^T)`` in the rotation block, ``m = (n_x, n_y, 1)``,
      ``b = (beta_x, beta_y, -beta . n)``.

    Any retraction that agrees with ``se3_exp`` to first order gives the same Hessian at a stationary point.
    The Huber part ``sum_k 2 w rho'' (J^T r)(J^T r)^T`` comes in through ``huber_term`` ((B, K) of
    ``2 w rho''``; None for least squares).
    """
    alpha = terms.residual * irls[:, None]
    beta = focal.mT @ alpha
    gamma = (beta * terms.bearing).sum(1)
    nx, ny = terms.bearing.unbind(1)
    zero = torch.zeros_like(nx)
    axis = torch.stack([ny, -nx, zero, zero, zero, terms.inv_depth], dim=1)
    mixed = (per_match_jtr * irls[:, None]) @ axis.mT
    hessian = -(mixed + mixed.mT)
    bearing = torch.cat([terms.bearing, torch.ones_like(zero)[:, None]], dim=1)
    coefficient = torch.cat([beta, -gamma[:, None]], dim=1)
    outer = bearing @ coefficient.mT
    hessian = hessian + torch.nn.functional.pad(0.5 * (outer + outer.mT), (0, 3, 0, 3))
    if huber_term is not None:
        hessian = hessian + (per_match_jtr * huber_term[:, None]) @ per_match_jtr.mT
    return hessian


# The no-grad iterations work on 11 monomials per match, in whose span every entry of [J_c | r_c] lies
# (c = u, v): b = (nx ny, nx^2, ny^2, nx, ny, 1/z, nx/z, ny/z, 1, r_u, r_v). Their weighted second moments
# sum_k w_k b_k b_k^T (one (11, K) x (K, 11) matmul) map linearly to the 7x7 normal matrix, so an iteration
# writes 8 rows into a preallocated buffer instead of building Jacobians. d n_x / d xi and d n_y / d xi as
# rows over b:
_DNX = ((0, -1.0),), ((1, 1.0), (8, 1.0)), ((4, -1.0),), ((5, 1.0),), (), ((6, -1.0),)
_DNY = ((2, -1.0), (8, -1.0)), ((0, 1.0),), ((3, 1.0),), (), ((5, 1.0),), ((7, -1.0),)


def _basis_rows(
    entries: tuple[tuple[tuple[int, float], ...], ...] = (), residual: int | None = None
) -> Tensor:
    """(7, 11) float64 constant: six derivative rows over the basis, or only a last row picking a residual."""
    matrix = torch.zeros(7, 11, dtype=torch.float64)
    for row, pairs in enumerate(entries):
        for column, value in pairs:
            matrix[row, column] = value
    if residual is not None:
        matrix[6, residual] = 1.0
    return matrix


# Pixel rows over the basis: [J_u | r_u] = fx DN_X + s DN_Y + PICK_U and [J_v | r_v] = fy DN_Y + PICK_V.
_DN_X, _DN_Y = _basis_rows(_DNX), _basis_rows(_DNY)
_PICK_U, _PICK_V = _basis_rows(residual=9), _basis_rows(residual=10)


def _moment_map(focal: Tensor) -> Tensor:
    """(B, 121, 49): the flattened 11x11 weighted basis moments -> the flattened 7x7
    ``sum_c [J_c | r_c]^T W [J_c | r_c]``."""
    dnx, dny, pick_u, pick_v = (m.to(focal) for m in (_DN_X, _DN_Y, _PICK_U, _PICK_V))
    fx, skew, fy = focal[:, 0, 0, None, None], focal[:, 0, 1, None, None], focal[:, 1, 1, None, None]
    lift = torch.stack([fx * dnx + skew * dny + pick_u, fy * dny + pick_v], dim=1)  # (B, 2, 7, 11)
    return torch.einsum("bcia,bcjd->badij", lift, lift).reshape(-1, 121, 49)


class _Moments:
    """Normal matrix and cost at a pose for the no-grad iterations (``_moment_map``).

    One buffer for the basis and one for the camera-frame points, with their row views made once: at these
    sizes a view costs about as much as an arithmetic operation.
    """

    def __init__(
        self, points_t: Tensor, offset: Tensor, focal: Tensor, weights: Tensor, min_depth: float,
        huber: float | None,
    ) -> None:
        batch, count = weights.shape
        self.points_t, self.offset, self.focal, self.weights = points_t, offset, focal, weights
        self.min_depth, self.huber = min_depth, huber
        self.map = _moment_map(focal)
        b = weights.new_empty(batch, 11, count)
        b[:, 8] = 1.0
        self.basis, self.basis_t = b, b.mT
        self.cam = weights.new_empty(batch, 3, count)
        self.depth, self.cam_xy = self.cam[:, 2], self.cam[:, :2]
        self.nxy, self.squares, self.nx, self.ny = b[:, 0], b[:, 1:3], b[:, 3], b[:, 4]
        self.bearing, self.inv_depth, self.inv_column, self.scaled = b[:, 3:5], b[:, 5], b[:, 5:6], b[:, 6:8]
        self.residual = b[:, 9:11]
        self.moments = weights.new_empty(batch, 11, 11)
        self.moments_flat = self.moments.view(batch, 1, 121)

    def __call__(self, pose: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, 4) poses -> normal matrices (B, 7, 7) (``H``, ``g``, ``r^T W r`` as in ``_normal_matrix``)
        and costs (B,)."""
        torch.baddbmm(pose[:, :, 3:], pose[:, :, :3], self.points_t, out=self.cam)
        valid = self.depth > self.min_depth
        torch.reciprocal(torch.where(valid, self.depth, 1.0), out=self.inv_depth)
        torch.mul(self.cam_xy, self.inv_column, out=self.bearing)
        torch.mul(self.bearing, self.inv_column, out=self.scaled)
        torch.mul(self.nx, self.ny, out=self.nxy)
        torch.square(self.bearing, out=self.squares)
        torch.baddbmm(self.offset, self.focal, self.bearing, out=self.residual)
        w_valid = torch.where(valid, self.weights, 0.0)
        if self.huber is None:
            irls = w_valid
        else:
            rho, first, _ = _robust(self.residual.square().sum(1), self.huber)
            irls = w_valid * first
        torch.matmul(self.basis * irls[:, None], self.basis_t, out=self.moments)
        normal = (self.moments_flat @ self.map).view(-1, 7, 7)
        cost = 0.5 * normal[:, 6, 6] if self.huber is None else 0.5 * (w_valid * rho).sum(-1)
        return normal, cost


# hat(omega) = omega @ _HAT viewed as (3, 3)
_HAT = torch.zeros(3, 9)
_HAT[0, 5], _HAT[0, 7], _HAT[1, 2], _HAT[1, 6], _HAT[2, 1], _HAT[2, 3] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0


def _rotation_no_grad(omega: Tensor) -> Tensor:
    """Rodrigues' formula in few operations for the no-grad iterations: (B, 3) -> (B, 3, 3).

    ``sin(t)/t = sinc(t/pi)`` and ``(1 - cos t)/t^2 = sinc(t/2pi)^2 / 2`` are finite at zero without branches.
    Same increment as :func:`dmm_align.geometry.se3.se3_exp`, in fewer operations.
    """
    theta = omega.norm(dim=-1)[:, None, None]
    a = torch.sinc(theta * (1.0 / torch.pi))
    b = torch.sinc(theta * (0.5 / torch.pi)).square()
    hat = (omega @ _HAT.to(omega)).view(-1, 3, 3)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return torch.addcmul(torch.addcmul(eye, a, hat), 0.5 * b, hat @ hat)


def _cayley_update(twist: Tensor, transform: Tensor) -> Tensor:
    """``[C(omega) | v] @ transform`` for (B, 6) twists and (B, 4, 4) transforms, differentiable.

    ``C`` is the Cayley map ``I + 4 / (4 + |omega|^2) (hat + hat^2 / 2)``: an exact rotation that agrees with
    Rodrigues' ``so3_exp`` to second order, with no square root (finite gradient at zero) and half the
    operations of :func:`se3_exp`, which matters for the one differentiable step at ~zero twist.
    """
    omega = twist[:, :3]
    hat = (omega @ _HAT.to(omega)).view(-1, 3, 3)
    scale = 4.0 / (4.0 + (omega * omega).sum(-1))[:, None, None]
    rotation = torch.eye(3, dtype=twist.dtype, device=twist.device) + scale * (hat + 0.5 * (hat @ hat))
    moved = rotation @ transform[:, :3]
    moved = moved + torch.nn.functional.pad(twist[:, 3:, None], (3, 0))
    return torch.cat([moved, transform[:, 3:]], dim=1)


def _camera(intrinsics: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """``F = [[fx, s], [0, fy]]`` (B, 2, 2) and ``c - u`` (B, 2, K) of (B, 3, 3) intrinsics and (B, K, 2)
    pixels."""
    focal = torch.triu(intrinsics[:, :2, :2])
    return focal, intrinsics[:, :2, 2:] - pixels.mT


def reprojection_residuals(transform: Tensor, pixels: Tensor, points: Tensor, intrinsics: Tensor) -> Tensor:
    """Reprojection residuals ``pi(K (R x + t)) - u`` in pixels, differentiable.

    Args:
        transform: (B, 4, 4) cloud-to-camera poses.
        pixels: (B, K, 2) pixel coordinates (x = column, y = row).
        points: (B, K, 3) cloud points.
        intrinsics: (B, 3, 3).

    Returns:
        (B, K, 2); points at depth <= 0 are evaluated at depth 1.

    Example:
        >>> K = torch.tensor([[[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]])
        >>> reprojection_residuals(torch.eye(4)[None], torch.tensor([[[320.0, 250.0]]]),
        ...                        torch.tensor([[[0.0, 0.0, 2.0]]]), K)
        tensor([[[  0., -10.]]])
    """
    focal, offset = _camera(intrinsics, pixels)
    return _terms(transform[:, :3], points.mT, offset, focal, 0.0).residual.mT


# ----------------------------------------------------------------------------------------------------------
# the solver


def _batched(name: str, tensor: Tensor, shape: tuple[int, ...], batch: int) -> Tensor:
    if tensor.dim() == len(shape):
        tensor = tensor.expand(batch, *shape)
    if tuple(tensor.shape) != (batch, *shape):
        expected = ", ".join(map(str, (batch, *shape)))
        raise ValueError(f"{name}: expected ({expected}), got {tuple(tensor.shape)}")
    return tensor


def _solve_spd(matrix: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """Solves ``matrix x = rhs`` for (B, 6, 6) SPD matrices by Cholesky: (B, 6) solutions and (B,) ok flags;
    the solution is zero where the factorization fails (no exception, no NaN: ``torch.where`` selects)."""
    chol, info = torch.linalg.cholesky_ex(matrix)
    solution = torch.cholesky_solve(rhs[..., None], chol)[..., 0]
    ok = info == 0
    return torch.where(ok[:, None], solution, torch.zeros_like(solution)), ok


def _reciprocal_condition(hessian: Tensor) -> Tensor:
    """``lambda_min / lambda_max`` of the Jacobi-scaled Hessian (unit-free in rotation vs translation), (B,);
    0 for a non-finite Hessian or a non-positive diagonal."""
    diagonal = hessian.diagonal(dim1=-2, dim2=-1)
    usable = (diagonal > 0).all(-1) & torch.isfinite(hessian).flatten(1).all(1)
    eye = torch.eye(6, dtype=hessian.dtype, device=hessian.device)
    scale = torch.where(usable[:, None], diagonal, torch.ones_like(diagonal)).rsqrt()
    scaled = torch.where(usable[:, None, None], hessian * (scale[:, :, None] * scale[:, None, :]), eye)
    eig = torch.linalg.eigvalsh(scaled)
    return torch.where(usable, eig[:, 0] / eig[:, -1], torch.zeros_like(eig[:, 0]))


def dpnp(
    pixels: Tensor,
    points: Tensor,
    weights: Tensor,
    intrinsics: Tensor,
    initial: Tensor,
    iterations: int = 10,
    huber: float | None = None,
    damping: float = 1e-3,
    tolerance: float | None = None,
    hessian: str = "exact",
    min_depth: float = 1e-3,
    min_front_fraction: float = 0.5,
    rcond: float | None = None,
) -> DPnPResult:
    """Weighted robust PnP by Levenberg-Marquardt on se(3), differentiable by the implicit function theorem.

    Minimizes ``1/2 sum_k w_k rho(|pi(K (R x_k + t)) - u_k|^2)`` over the cloud-to-camera pose. Variable
    match counts: pad with weight 0 (padded pixels / points may hold anything, NaN included). Weights < 0
    count as 0. Matches behind the camera (depth <= ``min_depth``) drop out of the cost while they are there.

    Args:
        pixels: (B, K, 2) pixel coordinates (x = column, y = row), as OpenCV.
        points: (B, K, 3) points in the cloud frame.
        weights: (B, K) non-negative match weights.
        intrinsics: (B, 3, 3) or (3, 3) pinhole camera matrices (skew allowed, last row (0, 0, 1)).
        initial: (B, 4, 4) or (4, 4) initial cloud-to-camera poses; used detached.
        iterations: Levenberg-Marquardt iterations at most (every trial step counts, accepted or not).
        huber: Huber threshold in pixels (IRLS weights ``min(1, huber / |r|)``); None for least squares.
        damping: initial Marquardt damping ``lambda`` (``H + lambda diag(H)``), divided by 10 after an
            accepted step and multiplied by 10 after a rejected one; 0 gives plain Gauss-Newton (every step
            taken).
        tolerance: converged when the step's largest twist component (radians, points' units) is below it;
            None gives 1e-10 in float64 and 1e-6 in float32.
        hessian: ``"exact"`` (default) or ``"gauss_newton"``: the Hessian of the backward step (module
            docstring). The iterations always use Gauss-Newton.
        min_depth: smallest depth (points' units) of a point counted in front of the camera.
        min_front_fraction: failure when less than this fraction of the weight is in front at the solution.
        rcond: failure when ``lambda_min / lambda_max`` of the Jacobi-scaled Gauss-Newton Hessian at the
            solution is below it; None gives 1e-10 in float64 and 1e-5 in float32.

    Returns:
        A :class:`DPnPResult`; ``transform`` carries the gradient when an input requires it and grad mode
        is on (then it is ``T*`` after one more, ~zero, Newton step; otherwise ``T*`` itself).

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]], dtype=torch.float64)
        >>> g = torch.Generator().manual_seed(0)
        >>> points = torch.rand(1, 50, 3, generator=g, dtype=torch.float64) + torch.tensor([-0.5, -0.5, 2.0])
        >>> pixels = (points @ K.T)[..., :2] / points[..., 2:]
        >>> start = se3_exp(torch.tensor([[0.05, 0.0, 0.0, 0.1, 0.0, 0.0]], dtype=torch.float64))
        >>> result = dpnp(pixels, points, torch.ones(1, 50, dtype=torch.float64), K, start)
        >>> bool(result.success), bool(torch.allclose(result.transform, torch.eye(4, dtype=torch.float64)))
        (True, True)
    """
    if hessian not in ("exact", "gauss_newton"):
        raise ValueError(f"hessian must be 'exact' or 'gauss_newton', got {hessian!r}")
    if pixels.dim() != 3 or pixels.shape[-1] != 2:
        raise ValueError(f"pixels: expected (B, K, 2), got {tuple(pixels.shape)}")
    batch, count = pixels.shape[:2]
    dtype, device = pixels.dtype, pixels.device
    points = _batched("points", points, (count, 3), batch)
    weights = _batched("weights", weights, (count,), batch)
    intrinsics = _batched("intrinsics", intrinsics, (3, 3), batch).to(dtype)
    initial = _batched("initial", initial, (4, 4), batch).detach().to(dtype)
    tolerance = (1e-10 if dtype == torch.float64 else 1e-6) if tolerance is None else float(tolerance)
    rcond = (1e-10 if dtype == torch.float64 else 1e-5) if rcond is None else float(rcond)
    eye4 = torch.eye(4, dtype=dtype, device=device).expand(batch, 4, 4)

    # --- validity; sanitized inputs where needed (torch.where: no NaN leaks into values or gradients) ----
    positive = weights > 0  # False for NaN
    too_few = positive.sum(-1) < MIN_MATCHES
    # One reduction decides whether anything needs sanitizing: a NaN or inf anywhere makes the sum
    # non-finite (a finite overflow only sends a clean batch down the careful path).
    total = pixels.detach().sum() + points.detach().sum() + weights.detach().sum()
    total = total + intrinsics.sum() + initial.sum()
    clean = count > 0 and bool(torch.isfinite(total) & (weights.detach().amin() >= 0) & ~too_few.any())
    if clean:
        bad_input = torch.zeros(batch, dtype=torch.bool, device=device)
        keep = None
        pixels_s, points_s, weights_s, intrinsics_s, initial_s = pixels, points, weights, intrinsics, initial
    else:
        weight_finite = torch.isfinite(weights)
        match_finite = torch.isfinite(pixels).all(-1) & torch.isfinite(points).all(-1)
        initial_finite = torch.isfinite(initial).flatten(1).all(1)
        bad_input = (
            ~weight_finite.all(-1)
            | (positive & ~match_finite).any(-1)
            | ~torch.isfinite(intrinsics).flatten(1).all(1)
            | ~initial_finite
        )
        keep = weight_finite & (weights >= 0) & match_finite & ~(bad_input | too_few)[:, None]
        # Left-out matches become (0, 0) <-> origin with weight 0: finite under any pose (a point at depth
        # <= min_depth is evaluated at depth 1), so they add nothing and no NaN reaches a value or gradient.
        pixels_s = torch.where(keep[..., None], pixels, torch.zeros_like(pixels))
        points_s = torch.where(keep[..., None], points, torch.zeros_like(points))
        weights_s = torch.where(keep, weights, torch.zeros_like(weights))
        eye3 = torch.eye(3, dtype=dtype, device=device).expand(batch, 3, 3)
        intrinsics_s = torch.where((bad_input | too_few)[:, None, None], eye3, intrinsics)
        initial_s = torch.where(initial_finite[:, None, None], initial, eye4)
    failed_early = bad_input | too_few

    with torch.no_grad():
        focal, offset = _camera(intrinsics_s.detach(), pixels_s.detach())
        points_t = points_s.detach().mT
        w = weights_s.detach()

        evaluate = _Moments(points_t, offset, focal, w, min_depth, huber)

        pose = initial_s[:, :3].clone()
        normal, cost = evaluate(pose)
        lam = torch.full((batch, 1, 1), float(damping), dtype=dtype, device=device)
        slack = 64.0 * torch.finfo(dtype).eps
        eye6 = torch.eye(6, dtype=dtype, device=device)
        done = failed_early.clone()
        converged = torch.zeros(batch, dtype=torch.bool, device=device)
        taken = torch.zeros(batch, dtype=torch.long, device=device)
        for _ in range(int(iterations)):
            if bool(done.all()):
                break
            # Marquardt: H + lambda diag(H). A singular H (a zero column) fails Cholesky and ends the sample.
            damped = normal[:, :6, :6] * (1.0 + lam * eye6)
            step, ok = _solve_spd(damped, -normal[:, :6, 6])
            active = ok & ~done
            step = torch.where(active[:, None], step, torch.zeros_like(step))
            candidate = _rotation_no_grad(step[:, :3]) @ pose
            candidate[:, :, 3] += step[:, 3:]
            c_normal, c_cost = evaluate(candidate)
            # Accept a cost that rises within rounding noise: near the optimum the Gauss-Newton step is
            # reliable while the cost difference is below what the sum can resolve (without this slack the
            # steps get rejected there, lambda explodes and the pose stalls at ~sqrt(eps) accuracy).
            accept = active & (c_cost <= cost + slack * cost.abs())  # False for a NaN cost
            if damping > 0:
                lam = (lam * torch.where(accept, 0.1, 10.0)[:, None, None]).clamp(_MIN_DAMPING, _MAX_DAMPING)
            else:
                accept = active & torch.isfinite(c_cost)
            pose = torch.where(accept[:, None, None], candidate, pose)
            normal = torch.where(accept[:, None, None], c_normal, normal)
            cost = torch.where(accept, c_cost, cost)
            taken += ~done
            converged |= active & (step.abs().amax(-1) < tolerance)
            done |= converged | ~ok

        # --- checks at the solution ---------------------------------------------------------------------
        hess = normal[:, :6, :6]
        depth = (pose[:, 2:3, :3] @ points_t)[:, 0] + pose[:, 2:3, 3]
        w_front = torch.where(depth > min_depth, w, torch.zeros_like(w))
        behind = ((w_front > 0).sum(-1) < MIN_MATCHES) | (
            w_front.sum(-1) < min_front_fraction * w.sum(-1)
        )
        finite = torch.isfinite(pose).flatten(1).all(1) & torch.isfinite(normal).flatten(1).all(1)
        ill = (torch.linalg.cholesky_ex(hess)[1] != 0) | (_reciprocal_condition(hess) < rcond)
        failure = torch.zeros(batch, dtype=torch.long, device=device)
        for code, flag in (
            (DPnPFailure.ILL_CONDITIONED, ill),
            (DPnPFailure.BEHIND_CAMERA, behind),
            (DPnPFailure.NON_FINITE, ~finite),
            (DPnPFailure.TOO_FEW_MATCHES, too_few),
            (DPnPFailure.NON_FINITE, bad_input),
        ):  # later entries take precedence
            failure = torch.where(flag, int(code), failure)
        success = failure == 0
        solution = torch.where(success[:, None, None], torch.cat([pose, eye4[:, 3:]], dim=1), initial_s)
        converged &= success
        cost = torch.where(success, cost, torch.zeros_like(cost))

    inputs = (pixels, points, weights, intrinsics)
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in inputs)
    if not needs_grad:
        return DPnPResult(solution, success, converged, taken, cost, failure)

    # --- one undamped Newton step from the detached solution with autograd on (the IFT gradient) -------
    focal, offset = _camera(intrinsics_s, pixels_s)
    terms = _terms(solution[:, :3], points_s.mT, offset, focal, min_depth)
    in_cost = terms.valid & success[:, None]
    w_graph = torch.where(in_cost if keep is None else in_cost & keep, weights_s, torch.zeros_like(weights_s))
    if huber is None:
        irls, second = w_graph, None
    else:
        _, first, second = _robust(terms.residual.square().sum(1), huber)
        irls = w_graph * first
    per_match_jtr = (terms.jacobian * terms.residual[:, :, None]).sum(1)  # (B, 6, K): J_k^T r_k
    grad_graph = per_match_jtr @ irls[..., None]
    with torch.no_grad():
        detached = terms.detach()
        irls_d = irls.detach()
        hess_step = hess  # J^T W J at the solution, from the last iteration
        if hessian == "exact":
            huber_term = None if second is None else 2.0 * w_graph.detach() * second.detach()
            exact = hess_step + _curvature_hessian(
                detached, focal.detach(), irls_d, per_match_jtr.detach(), huber_term
            )
            # The exact Hessian is PD at a strict minimum; where it is not (a saddle, huge residuals) take
            # Gauss-Newton's rather than step uphill.
            exact_ok = torch.linalg.cholesky_ex(exact)[1] == 0
            hess_step = torch.where(exact_ok[:, None, None], exact, hess_step)
        hess_step = torch.where(success[:, None, None], hess_step, torch.eye(6, dtype=dtype, device=device))
    step, _ = _solve_spd(hess_step, -grad_graph[..., 0])
    transform = torch.where(success[:, None, None], _cayley_update(step, solution), initial_s)
    return DPnPResult(transform, success, converged, taken, cost, failure)


# ----------------------------------------------------------------------------------------------------------
# initialization


def initial_pose_ransac(
    pixels: Tensor,
    points: Tensor,
    weights: Tensor,
    intrinsics: Tensor,
    top: int = 200,
    fallback: Tensor | None = None,
    reprojection_error: float = 8.0,
    ransac_iterations: int = 1000,
    confidence: float = 0.99,
    seed: int | None = 0,
) -> tuple[Tensor, Tensor]:
    """Initial poses for :func:`dpnp` from OpenCV PnP-RANSAC on each sample's ``top`` highest-weight matches.

    No gradient (OpenCV on the CPU, one sample at a time). Matches with weight <= 0 or non-finite values are
    left out; a sample with fewer than four left, or on which OpenCV fails, gets ``fallback`` (e.g. the
    previous loop round's pose; identity when None) and ``success`` False.

    Args:
        pixels: (B, K, 2) pixel coordinates (x = column, y = row).
        points: (B, K, 3) cloud points.
        weights: (B, K) match weights.
        intrinsics: (B, 3, 3) or (3, 3).
        top: matches per sample handed to RANSAC (the highest weights).
        fallback: (B, 4, 4) or (4, 4) poses for failed samples.
        reprojection_error, ransac_iterations, confidence, seed: passed to
            :func:`dmm_align.geometry.pnp.solve_pnp_ransac` (P3P minimal samples).

    Returns:
        transform: (B, 4, 4) poses in the pixels' dtype and device, detached.
        success: (B,) bool.

    Example:
        >>> K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        >>> g = torch.Generator().manual_seed(0)
        >>> points = torch.rand(1, 60, 3, generator=g) + torch.tensor([0, 0, 2.0])
        >>> pixels = (points @ K.T)[..., :2] / points[..., 2:]
        >>> transform, success = initial_pose_ransac(pixels, points, torch.ones(1, 60), K, top=30)
        >>> bool(success), bool(torch.allclose(transform, torch.eye(4), atol=1e-3))
        (True, True)
    """
    from dmm_align.geometry.pnp import solve_pnp_ransac  # OpenCV, imported when used

    batch = pixels.shape[0]
    dtype, device = pixels.dtype, pixels.device
    intrinsics = _batched("intrinsics", intrinsics, (3, 3), batch)
    if fallback is None:
        fallback = torch.eye(4, dtype=dtype, device=device)
    fallback = _batched("fallback", fallback, (4, 4), batch).detach().to(dtype)
    with torch.no_grad():
        pix = pixels.detach().cpu().to(torch.float64)
        pts = points.detach().cpu().to(torch.float64)
        w = weights.detach().cpu().to(torch.float64)
        kmat = intrinsics.detach().cpu().to(torch.float64)
        usable = torch.isfinite(w) & (w > 0) & torch.isfinite(pix).all(-1) & torch.isfinite(pts).all(-1)
        ranked = torch.where(usable, w, torch.full_like(w, -math.inf))
        order = torch.argsort(ranked, dim=-1, descending=True, stable=True)[:, : max(int(top), 0)]
        poses, success = [], []
        for b in range(batch):
            chosen = order[b][usable[b, order[b]]]
            transform, _ = solve_pnp_ransac(
                pix[b, chosen], pts[b, chosen], kmat[b], iterations=ransac_iterations,
                reprojection_error=reprojection_error, confidence=confidence, seed=seed,
            )
            success.append(transform is not None)
            poses.append(transform.to(device=device, dtype=dtype) if transform is not None else fallback[b])
    return torch.stack(poses), torch.tensor(success, dtype=torch.bool, device=device)
