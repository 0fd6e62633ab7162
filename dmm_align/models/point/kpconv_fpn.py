"""KPConv-FPN point encoder of 2D3D-MATR (GeoTransformer's backbone), pure PyTorch.

Stage i works at pyramid level i (voxel ``voxel_size * 2**i``, radius ``radius_factor * voxel_size *
2**i``, KPConv sigma ``sigma_factor * voxel_size * 2**i``) with width ``init_dim * 2**(i + 1)``:

- stage 0: KPConvBlock(in, init_dim), KPResidualBlock(init_dim, 2 init_dim);
- stage i > 0: strided KPResidualBlock from level i - 1 (level i - 1 radius), then two KPResidualBlocks;
- decoder, level L - 2 down to 0: upsample the coarser latent (nearest, or inverse-distance over
  ``upsample_neighbors``), concatenate the stage skip, UnaryBlock to the stage width;
- ``out_proj``: Linear(2 init_dim, fine_dim) on level 0.

Coarse features are the last encoder stage (width ``init_dim * 2**num_stages``) at the coarsest level;
fine features are ``out_proj`` at level 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from dmm_align.models.base import PointBackbone
from dmm_align.models.features import PointFeatures, PointPyramid, PyramidRecipe
from dmm_align.models.point.kpconv import InfluenceCache, KPConvBlock, KPResidualBlock, UnaryBlock
from dmm_align.models.point.ops import (
    SearchBackend,
    build_pyramid_from,
    calibrate_neighbors,
    knn_interpolate,
    nearest_upsample,
)
from dmm_align.registry import AXES

__all__ = ["KPConvFPN"]


@AXES["point_backbone"].register("kpconv_fpn")
class KPConvFPN(PointBackbone):
    """KPConv-FPN encoder over packed clouds.

    Args:
        in_channels: input feature width (the input features are ones, as in the reference).
        init_dim: width of the first KPConv; stage i has width ``init_dim * 2**(i + 1)``.
        fine_dim: width of the fine (level-0) output.
        num_stages: pyramid levels L (>= 2).
        voxel_size: level-0 voxel size in metres (the input resolution; 2.5 cm in 2D3D-MATR).
        kernel_size: kernel points per KPConv.
        radius_factor: KPConv / neighbourhood radius in voxels (2D3D-MATR ``kpconv_radius`` 2.5).
        sigma_factor: kernel-point influence distance in voxels (2D3D-MATR ``kpconv_sigma`` 2.0).
        neighbor_limits: per-level neighbour caps (from :func:`calibrate_neighbors`); saved as a buffer so a
            checkpoint keeps them.
        upsample_neighbors: 1 = nearest upsampling (GeoTransformer); k > 1 = inverse squared-distance
            interpolation over the k nearest coarser points within twice the radius (2D3D-MATR).
        voxelize_input: grid-subsample the input at ``voxel_size`` to make level 0 (2D3D-MATR feeds clouds
            that are already at that resolution and does not).
        norm_groups: GroupNorm groups (at most; reduced to a divisor of narrow widths).
        negative_slope: LeakyReLU slope.
        search_backend: radius search backend of the pyramid (see :mod:`dmm_align.models.point.ops`).
        fused_kpconv: every KPConv's ``fused`` (:class:`~dmm_align.models.point.kpconv.KPConv`): None aggregates
            with the fused CPU kernel where it is built, True always, False never (the PyTorch path).
    """

    def __init__(
        self,
        in_channels: int = 1,
        init_dim: int = 64,
        fine_dim: int = 128,
        num_stages: int = 4,
        voxel_size: float = 0.025,
        kernel_size: int = 15,
        radius_factor: float = 2.5,
        sigma_factor: float = 2.0,
        neighbor_limits: Sequence[int] = (40, 40, 40, 40),
        upsample_neighbors: int = 1,
        voxelize_input: bool = False,
        norm_groups: int = 32,
        negative_slope: float = 0.2,
        search_backend: SearchBackend = "auto",
        fused_kpconv: bool | None = None,
    ) -> None:
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"num_stages must be >= 2, got {num_stages}")
        limits = [int(limit) for limit in neighbor_limits]
        if len(limits) != num_stages:
            raise ValueError(f"neighbor_limits has {len(limits)} entries for {num_stages} stages")
        self.in_channels = in_channels
        self.num_stages = num_stages
        self.voxel_size = float(voxel_size)
        self.radius_factor = float(radius_factor)
        self.sigma_factor = float(sigma_factor)
        self.upsample_neighbors = int(upsample_neighbors)
        self.voxelize_input = bool(voxelize_input)
        self.search_backend: SearchBackend = search_backend
        self.register_buffer("neighbor_limits", torch.tensor(limits, dtype=torch.long))

        widths = [init_dim * 2 ** (i + 1) for i in range(num_stages)]
        self.coarse_dim = widths[-1]
        self.fine_dim = fine_dim
        common = {"norm_groups": norm_groups, "negative_slope": negative_slope}
        kpconv = {**common, "fused": fused_kpconv}

        def radius(level: int) -> float:
            return radius_factor * voxel_size * 2**level

        def sigma(level: int) -> float:
            return sigma_factor * voxel_size * 2**level

        stages: list[nn.ModuleList] = [
            nn.ModuleList(
                [
                    KPConvBlock(in_channels, init_dim, kernel_size, radius(0), sigma(0), **kpconv),
                    KPResidualBlock(init_dim, widths[0], kernel_size, radius(0), sigma(0), **kpconv),
                ]
            )
        ]
        for level in range(1, num_stages):
            prev, width = widths[level - 1], widths[level]
            stages.append(
                nn.ModuleList(
                    [
                        KPResidualBlock(
                            prev, prev, kernel_size, radius(level - 1), sigma(level - 1), True, **kpconv
                        ),
                        KPResidualBlock(prev, width, kernel_size, radius(level), sigma(level), **kpconv),
                        KPResidualBlock(width, width, kernel_size, radius(level), sigma(level), **kpconv),
                    ]
                )
            )
        self.encoder = nn.ModuleList(stages)
        self.decoder = nn.ModuleList(
            [
                UnaryBlock(widths[level + 1] + widths[level], widths[level], **common)
                for level in range(num_stages - 1)
            ]
        )
        self.out_proj = nn.Linear(widths[0], fine_dim)

    @torch.no_grad()
    def calibrate(self, clouds: Iterable[Tensor | np.ndarray]) -> list[int]:
        """Sets the per-level neighbour caps from data (:func:`calibrate_neighbors`) and returns them."""
        limits = calibrate_neighbors(
            clouds, self.num_stages, self.voxel_size, self.radius_factor,
            voxelize_input=self.voxelize_input, backend=self.search_backend,
        )
        self.neighbor_limits.copy_(torch.tensor(limits, dtype=torch.long))
        return limits

    def pyramid_recipe(self) -> PyramidRecipe:
        """What this encoder builds its point graph with (its calibrated neighbour caps included)."""
        return PyramidRecipe(self.num_stages, self.voxel_size, self.radius_factor,
                             tuple(int(n) for n in self.neighbor_limits.tolist()), self.upsample_neighbors,
                             self.voxelize_input, self.search_backend)

    def build_pyramid(self, points: Tensor, lengths: Tensor) -> PointPyramid:
        """The point graph this encoder expects (also usable in a data loader's collate)."""
        return build_pyramid_from(self.pyramid_recipe(), points, lengths)

    def _upsample(self, feats: Tensor, pyramid: PointPyramid, level: int) -> Tensor:
        """Level ``level + 1`` features -> level ``level`` points."""
        indices = pyramid.upsampling[level]
        if self.upsample_neighbors == 1:
            return nearest_upsample(feats, indices)
        return knn_interpolate(pyramid.points[level], pyramid.points[level + 1], feats, indices)

    def forward(self, points: Tensor, lengths: Tensor, pyramid: PointPyramid | None = None) -> PointFeatures:
        """Encodes a packed batch of clouds.

        Args:
            points: (sum_b N_b, 3) packed points.
            lengths: (B,) points per sample.
            pyramid: a prebuilt :meth:`build_pyramid` of these points (then ``points`` and ``lengths`` are
                not read); built here, without gradients, when None.

        Returns:
            :class:`PointFeatures` with coarse features (N_c, init_dim * 2**L) at the coarsest level and fine
            features (N_0, fine_dim) at level 0.
        """
        if pyramid is None:
            pyramid = self.build_pyramid(points, lengths)
        if pyramid.num_levels != self.num_stages:
            raise ValueError(f"pyramid has {pyramid.num_levels} levels, the encoder {self.num_stages}")
        level_points = pyramid.points
        level_lengths = [[int(n) for n in lengths_i.tolist()] for lengths_i in pyramid.lengths]

        feats = level_points[0].new_ones(level_points[0].shape[0], self.in_channels)
        cache: InfluenceCache = {}  # KPConvs on the same graph share their kernel influences
        skips: list[Tensor] = []
        for level, blocks in enumerate(self.encoder):
            if level == 0:
                first, second = blocks
                neighbors = pyramid.neighbors[0]
                feats = first(feats, level_points[0], level_points[0], neighbors, level_lengths[0], cache)
                feats = second(
                    feats, level_points[0], level_points[0], neighbors, level_lengths[0], level_lengths[0],
                    cache,
                )
            else:
                strided, *rest = blocks
                feats = strided(
                    feats,
                    level_points[level],
                    level_points[level - 1],
                    pyramid.subsampling[level - 1],
                    level_lengths[level - 1],
                    level_lengths[level],
                    cache,
                )
                for block in rest:
                    feats = block(
                        feats,
                        level_points[level],
                        level_points[level],
                        pyramid.neighbors[level],
                        level_lengths[level],
                        level_lengths[level],
                        cache,
                    )
            skips.append(feats)
        cache.clear()

        latent = skips[-1]
        for level in range(self.num_stages - 2, -1, -1):
            upsampled = self._upsample(latent, pyramid, level)
            latent = self.decoder[level](torch.cat([upsampled, skips[level]], dim=1), level_lengths[level])
        feats_f = self.out_proj(latent)

        return PointFeatures(
            points_c=level_points[-1],
            lengths_c=pyramid.lengths[-1],
            feats_c=skips[-1],
            points_f=level_points[0],
            lengths_f=pyramid.lengths[0],
            feats_f=feats_f,
            pyramid=pyramid,
            level_c=self.num_stages - 1,
            level_f=0,
        )
