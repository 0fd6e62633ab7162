"""Rigid KPConv (Thomas et al. 2019) in pure PyTorch, and the blocks of a KPConv-FPN.

Following GeoTransformer / 2D3D-MATR, a KPConv of radius ``r`` and influence distance ``sigma`` places
its kernel points in a ball of radius ``r`` (one at the centre, the others near ``0.66 r``) and weights a
neighbour at offset ``y`` from the query by ``max(0, 1 - |y - x_k| / sigma)`` for kernel point ``x_k``.
Aggregated features are divided by the number of (non-padding) neighbours.

Features are packed ``(N, C)`` over the batch; normalization is a per-sample GroupNorm, so a sample's
output never depends on the other samples of its batch.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dmm_align.models.point import native
from dmm_align.models.point.ops import gather_padded, gather_rows, local_maxpool

__all__ = [
    "kernel_points",
    "group_count",
    "PackedGroupNorm",
    "UnaryBlock",
    "KPConv",
    "KPConvBlock",
    "KPResidualBlock",
    "InfluenceCache",
    "kernel_influence",
]

# Mean distance of the outer kernel points to the centre, as a fraction of the KPConv radius (reference).
KERNEL_RATIO = 0.66


@functools.lru_cache(maxsize=16)
def _unit_disposition(num_points: int, iterations: int = 300) -> tuple[tuple[float, float, float], ...]:
    """Repulsion-optimized kernel disposition in the unit ball, centre point fixed (deterministic)."""
    count = num_points - 1
    if count == 0:
        return ((0.0, 0.0, 0.0),)
    # deterministic Fibonacci-sphere start, then clipped gradient steps on the reference energy
    # sum 1/|xi - xj| + 5 |x|^2
    t = np.arange(count) + 0.5
    polar = np.arccos(1.0 - 2.0 * t / count)
    azimuth = math.pi * (1.0 + math.sqrt(5.0)) * t
    shell = 0.5 * np.stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1
    )
    points = np.concatenate([np.zeros((1, 3)), shell], axis=0)
    step = 1e-2
    for _ in range(iterations):
        diff = points[:, None] - points[None]  # (K, K, 3)
        sq_dist = (diff**2).sum(-1)
        force = (diff / (sq_dist[..., None] ** 1.5 + 1e-6)).sum(1) - 10.0 * points
        force[0] = 0.0
        norm = np.linalg.norm(force, axis=1, keepdims=True)
        points = points + np.minimum(step * norm, 0.05) * force / (norm + 1e-6)
        step *= 0.9995
    points = points * (KERNEL_RATIO / np.linalg.norm(points[1:], axis=1).mean())
    return tuple(tuple(float(v) for v in row) for row in points)


def kernel_points(num_points: int, radius: float) -> Tensor:
    """Fixed kernel disposition: point 0 at the centre, the others near ``0.66 * radius``.

    Computed in ~10 ms at first use (then cached) by a fixed float64 optimization: no randomness.

    Args:
        num_points: number of kernel points K (>= 1).
        radius: KPConv radius.

    Returns:
        (K, 3) float32 kernel points, all within ``radius``.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    return torch.tensor(_unit_disposition(num_points), dtype=torch.float32) * radius


def group_count(num_channels: int, max_groups: int) -> int:
    """Largest divisor of ``num_channels`` not above ``max_groups`` (GroupNorm groups for any width)."""
    return max(g for g in range(1, min(max_groups, num_channels) + 1) if num_channels % g == 0)


class PackedGroupNorm(nn.Module):
    """GroupNorm over packed (N, C) features, statistics per sample.

    ``nn.GroupNorm`` applied to each sample's (1, C, N_b) features (GeoTransformer's GroupNorm with batch
    size 1), on a transposed view of the packed (N, C) features.
    """

    def __init__(self, num_channels: int, max_groups: int = 32, eps: float = 1e-5) -> None:
        super().__init__()
        self.num_channels = num_channels
        self.num_groups = group_count(num_channels, max_groups)
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))

    def _norm(self, x: Tensor) -> Tensor:
        # the (1, C, N) view of the packed features is the reference's layout; group_norm reads it in place
        # and runs several times faster, forward and backward, than statistics over (N, G, C / G)
        return F.group_norm(x.t()[None], self.num_groups, self.weight, self.bias, self.eps)[0].t()

    def forward(self, x: Tensor, lengths: Sequence[int]) -> Tensor:
        """Normalizes.

        Args:
            x: (N, C) packed features.
            lengths: points per sample (Python ints, summing to N).

        Returns:
            (N, C) normalized features.
        """
        if len(lengths) == 1:
            return self._norm(x)
        parts = [self._norm(part) if part.shape[0] > 0 else part for part in torch.split(x, list(lengths))]
        return torch.cat(parts, dim=0)

    def extra_repr(self) -> str:
        return f"{self.num_channels}, groups={self.num_groups}"


class UnaryBlock(nn.Module):
    """Linear -> per-sample GroupNorm -> optional LeakyReLU on packed features."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        activation: bool = True,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
    ) -> None:
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = PackedGroupNorm(out_channels, norm_groups)
        self.act = nn.LeakyReLU(negative_slope, inplace=True) if activation else nn.Identity()

    def forward(self, x: Tensor, lengths: Sequence[int]) -> Tensor:
        """(N, C_in) -> (N, C_out)."""
        return self.act(self.norm(self.mlp(x), lengths))


InfluenceCache = dict[tuple, tuple[Tensor, tuple[Tensor, Tensor]]]


@torch.no_grad()
def kernel_influence(
    q_points: Tensor, s_points: Tensor, neighbors: Tensor, kernel: Tensor, sigma: float
) -> tuple[Tensor, Tensor]:
    """Linear kernel-point influences ``max(0, 1 - |(s - q) - x_k| / sigma)`` of the neighbours.

    Args:
        q_points: (M, 3) query points.
        s_points: (N, 3) support points.
        neighbors: (M, H) neighbour indices padded with N.
        kernel: (K, 3) kernel points.
        sigma: influence distance.

    Returns:
        weights: (M, K, H) influence of neighbour h on kernel point k (0 for padding).
        counts: (M,) number of real neighbours, at least 1.
    """
    valid = neighbors < s_points.shape[0]  # (M, H)
    dtype = torch.promote_types(s_points.dtype, torch.float32)
    # full precision even under autocast: the expansion below cancels large terms
    with torch.autocast(device_type=s_points.device.type, enabled=False):
        offsets = (gather_padded(s_points, neighbors) - q_points[:, None]).to(dtype)  # (M, H, 3)
        kernel = kernel.to(dtype)
        # |o - x|^2 = |o|^2 - 2 x.o + |x|^2, built in place as (M, K, H)
        sq_dist = torch.matmul(kernel, offsets.transpose(1, 2)).mul_(-2.0)  # (M, K, H)
        sq_dist.add_(offsets.pow(2).sum(-1)[:, None, :]).add_(kernel.pow(2).sum(-1)[None, :, None])
        weights = sq_dist.clamp_min_(0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_min_(0.0)
        weights.mul_(valid[:, None, :])
    return weights, valid.sum(1).clamp_min(1)


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear influence.

    Args:
        in_channels: input feature width.
        out_channels: output feature width.
        kernel_size: number of kernel points K.
        radius: kernel radius (kernel points lie within it); also the neighbourhood radius of the level.
        sigma: influence distance of a kernel point.
        bias: add a learned bias.
        chunk_size: queries processed at once (bounds the memory of the influence tensor).
        fused: aggregate with the fused CPU kernel (:mod:`dmm_align.models.point.native`: influences computed
            in place, no (M, K, H) or (M, H, C) tensor; 2-3x faster forward and backward on a CPU, the same
            values to float32 rounding). None: where it is built and the features are float32 on a CPU;
            True: always (an error where it cannot be); False: never.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        bias: bool = False,
        chunk_size: int = 32768,
        fused: bool | None = None,
    ) -> None:
        super().__init__()
        self.fused = fused
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = radius
        self.sigma = sigma
        self.chunk_size = chunk_size
        self.weights = nn.Parameter(torch.empty(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", kernel_points(kernel_size, radius))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        bound = 1.0 / math.sqrt(self.kernel_size * self.in_channels)
        nn.init.uniform_(self.weights, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def _influence(
        self, q_points: Tensor, s_points: Tensor, neighbors: Tensor, start: int, cache: InfluenceCache | None
    ) -> tuple[Tensor, Tensor]:
        """Influences of the queries ``start : start + chunk_size``, shared through ``cache`` when given."""
        stop = start + self.chunk_size
        if cache is None:
            return kernel_influence(
                q_points[start:stop], s_points, neighbors[start:stop], self.kernel_points, self.sigma
            )
        kernel_key = tuple(self.kernel_points.flatten().tolist())
        key = (id(neighbors), start, self.chunk_size, self.sigma, kernel_key)
        entry = cache.get(key)
        if entry is None or entry[0] is not neighbors:
            influence = kernel_influence(
                q_points[start:stop], s_points, neighbors[start:stop], self.kernel_points, self.sigma
            )
            entry = (neighbors, influence)
            cache[key] = entry
        return entry[1]

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbors: Tensor,
        cache: InfluenceCache | None = None,
    ) -> Tensor:
        """Convolves support features at the query points.

        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points.
            s_points: (N, 3) support points.
            neighbors: (M, H) neighbour indices, padded with N.
            cache: optional dict shared by the KPConvs of one forward pass: convolutions on the same
                neighbour tensor with the same kernel points and sigma then compute the influences once.

        Returns:
            (M, C_out) query features.
        """
        weight = self.weights.reshape(self.kernel_size * self.in_channels, self.out_channels)
        if self._uses_fused(s_feats):
            kernel_feats = native.kpconv_aggregate(
                s_feats, q_points, s_points, neighbors, self.kernel_points, self.sigma
            )  # (M, K, C_in)
            counts = (neighbors < s_points.shape[0]).sum(1).clamp_min(1)  # (M,)
            out = kernel_feats.reshape(kernel_feats.shape[0], -1) @ weight / counts[:, None].to(kernel_feats.dtype)
            return out if self.bias is None else out + self.bias
        padded_feats = torch.cat([s_feats, s_feats.new_zeros(1, s_feats.shape[1])], dim=0)  # (N + 1, C_in)
        outputs = []
        for start in range(0, max(q_points.shape[0], 1), self.chunk_size):
            # (m, K, H) influences, (m,) neighbour counts
            influence, counts = self._influence(q_points, s_points, neighbors, start, cache)
            # (m, H, C_in)
            neighbor_feats = gather_rows(padded_feats, neighbors[start : start + self.chunk_size])
            kernel_feats = torch.bmm(influence.to(s_feats.dtype), neighbor_feats)  # (m, K, C_in)
            out = kernel_feats.reshape(kernel_feats.shape[0], -1) @ weight  # (m, C_out)
            outputs.append(out / counts[:, None].to(out.dtype))
        out = outputs[0] if len(outputs) == 1 else torch.cat(outputs, dim=0)
        if self.bias is not None:
            out = out + self.bias
        return out

    def _uses_fused(self, s_feats: Tensor) -> bool:
        """Whether this call aggregates with the fused kernel (see ``fused``)."""
        if self.fused is False:
            return False
        eligible = s_feats.device.type == "cpu" and s_feats.dtype == torch.float32
        if self.fused is None:
            return eligible and native.native_available()
        if not eligible:
            raise ValueError(f"KPConv(fused=True) takes float32 CPU features, got {s_feats.dtype} on {s_feats.device}")
        if not native.native_available():
            raise RuntimeError("KPConv(fused=True): the fused kernel could not be built (see the log); fused=None "
                               "falls back to the PyTorch path")
        return True

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"radius={self.radius:g}, sigma={self.sigma:g}, bias={self.bias is not None}"
        )


class KPConvBlock(nn.Module):
    """KPConv -> per-sample GroupNorm -> LeakyReLU."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
        fused: bool | None = None,
    ) -> None:
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius, sigma, fused=fused)
        self.norm = PackedGroupNorm(out_channels, norm_groups)
        self.act = nn.LeakyReLU(negative_slope, inplace=True)

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbors: Tensor,
        q_lengths: Sequence[int],
        cache: InfluenceCache | None = None,
    ) -> Tensor:
        """(N, C_in) support features -> (M, C_out) query features (``q_lengths``: queries per sample)."""
        return self.act(self.norm(self.conv(s_feats, q_points, s_points, neighbors, cache), q_lengths))


class KPResidualBlock(nn.Module):
    """KPConv bottleneck residual block (unary -> KPConv -> unary, + shortcut), optionally strided.

    A strided block convolves level-i features at level-(i+1) points through the subsampling graph and
    max-pools the shortcut over the same graph.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        strided: bool = False,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
        fused: bool | None = None,
    ) -> None:
        super().__init__()
        self.strided = strided
        mid_channels = max(out_channels // 4, 1)
        self.unary1 = UnaryBlock(in_channels, mid_channels, True, norm_groups, negative_slope)
        self.conv = KPConvBlock(
            mid_channels, mid_channels, kernel_size, radius, sigma, norm_groups, negative_slope, fused
        )
        self.unary2 = UnaryBlock(mid_channels, out_channels, False, norm_groups, negative_slope)
        self.shortcut = (
            UnaryBlock(in_channels, out_channels, False, norm_groups, negative_slope)
            if in_channels != out_channels
            else None
        )
        self.act = nn.LeakyReLU(negative_slope, inplace=True)

    def forward(
        self,
        s_feats: Tensor,
        q_points: Tensor,
        s_points: Tensor,
        neighbors: Tensor,
        s_lengths: Sequence[int],
        q_lengths: Sequence[int],
        cache: InfluenceCache | None = None,
    ) -> Tensor:
        """Applies the block.

        Args:
            s_feats: (N, C_in) support features.
            q_points: (M, 3) query points (M = N, the same points, unless strided).
            s_points: (N, 3) support points.
            neighbors: (M, H) neighbours of the queries in the support, padded with N.
            s_lengths: support points per sample.
            q_lengths: query points per sample.
            cache: influence cache shared by the KPConvs of one forward pass (see :class:`KPConv`).

        Returns:
            (M, C_out) query features.
        """
        residual = self.unary1(s_feats, s_lengths)
        residual = self.conv(residual, q_points, s_points, neighbors, q_lengths, cache)
        residual = self.unary2(residual, q_lengths)
        shortcut = local_maxpool(s_feats, neighbors) if self.strided else s_feats
        if self.shortcut is not None:
            shortcut = self.shortcut(shortcut, q_lengths)
        return self.act(residual + shortcut)
