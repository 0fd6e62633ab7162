"""Typed outputs of the image and point encoders.

Naming: ``_c`` / ``_f`` for the coarse / fine level. Every object is frozen and returned, never mutated.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

__all__ = ["ImageFeatures", "PyramidRecipe", "PointPyramid", "PointFeatures", "PairFeatures"]


@dataclass(frozen=True)
class ImageFeatures:
    """Feature maps of an image encoder.

    A feature cell ``(i, j)`` of a map with stride ``s`` is centred on network-input pixel ``(row, col) =
    (s * i, s * j)`` (strided convolutions with "same" padding sample the top-left pixel of each block).

    Attributes:
        feats_c: (B, C_c, h / stride_c, w / stride_c) coarse feature map.
        feats_f: (B, C_f, h / stride_f, w / stride_f) fine feature map.
        stride_c: stride of ``feats_c`` with respect to the network input.
        stride_f: stride of ``feats_f`` with respect to the network input.
    """

    feats_c: Tensor
    feats_f: Tensor
    stride_c: int
    stride_f: int

    @property
    def dim_c(self) -> int:
        return int(self.feats_c.shape[1])

    @property
    def dim_f(self) -> int:
        return int(self.feats_f.shape[1])


@dataclass(frozen=True)
class PyramidRecipe:
    """Everything a point pyramid is built from besides the points (``build_point_pyramid``'s arguments), so a
    pyramid built elsewhere (in a data loader worker) is known to be the one an encoder would build.

    Attributes:
        num_stages: levels L.
        voxel_size: level-0 voxel size.
        radius_factor: neighbourhood radius in voxels.
        neighbor_limits: L neighbour caps.
        upsample_neighbors: neighbours of the upsampling graph.
        voxelize_input: whether level 0 is grid-subsampled too.
        backend: radius search backend.
    """

    num_stages: int
    voxel_size: float
    radius_factor: float
    neighbor_limits: tuple[int, ...]
    upsample_neighbors: int = 1
    voxelize_input: bool = False
    backend: str = "auto"


@dataclass(frozen=True)
class PointPyramid:
    """Packed multi-level point graph of a batch (built once per batch, without gradients).

    Level 0 is the input cloud (optionally voxelized); level ``i > 0`` is the voxel-grid subsampling of
    level ``i - 1``. Every neighbour index tensor is padded with the number of support points (a "shadow"
    index one past the last real point) and lists neighbours nearest first, never across samples.

    Attributes:
        points: per level, (N_i, 3) packed points.
        lengths: per level, (B,) number of points per sample.
        neighbors: per level, (N_i, K_i) radius neighbours of level i in level i (radius ``radii[i]``).
        subsampling: per level i < L - 1, (N_{i+1}, K_i) neighbours of level i + 1 points in level i
            (radius ``radii[i]``), the pooling graph of the strided blocks.
        upsampling: per level i < L - 1, (N_i, U) nearest level i + 1 points of level i points
            (radius ``2 * radii[i]``), the decoder's upsampling graph.
        voxel_sizes: per level, the voxel size of its grid (level 0: the nominal input resolution).
        radii: per level, the neighbourhood (and KPConv) radius.
        recipe: what it was built with; None when unknown.
    """

    points: tuple[Tensor, ...]
    lengths: tuple[Tensor, ...]
    neighbors: tuple[Tensor, ...]
    subsampling: tuple[Tensor, ...]
    upsampling: tuple[Tensor, ...]
    voxel_sizes: tuple[float, ...]
    radii: tuple[float, ...]
    recipe: PyramidRecipe | None = None

    @property
    def num_levels(self) -> int:
        return len(self.points)

    def to(self, device: torch.device | str) -> PointPyramid:
        def move(tensors: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
            return tuple(t.to(device) for t in tensors)

        return replace(self, points=move(self.points), lengths=move(self.lengths), neighbors=move(self.neighbors),
                       subsampling=move(self.subsampling), upsampling=move(self.upsampling))

    @property
    def batch_size(self) -> int:
        return int(self.lengths[0].shape[0])


@dataclass(frozen=True)
class PointFeatures:
    """Per-point features of a point encoder, packed over the batch.

    Attributes:
        points_c: (N_c, 3) coarse points (nodes), ``pyramid.points[level_c]``.
        lengths_c: (B,) coarse points per sample.
        feats_c: (N_c, C_c) coarse features.
        points_f: (N_f, 3) fine points, ``pyramid.points[level_f]``.
        lengths_f: (B,) fine points per sample.
        feats_f: (N_f, C_f) fine features.
        pyramid: the point graph the features were computed on.
        level_c: pyramid level of the coarse features (the coarsest level).
        level_f: pyramid level of the fine features.
    """

    points_c: Tensor
    lengths_c: Tensor
    feats_c: Tensor
    points_f: Tensor
    lengths_f: Tensor
    feats_f: Tensor
    pyramid: PointPyramid
    level_c: int
    level_f: int = 0

    @property
    def dim_c(self) -> int:
        return int(self.feats_c.shape[1])

    @property
    def dim_f(self) -> int:
        return int(self.feats_f.shape[1])


@dataclass(frozen=True)
class PairFeatures:
    """Both sides' features of a batch: the output of the encode stage.

    Attributes:
        img: image features, None when the image backbone is ``none``.
        pcd: point features, None when the point backbone is ``none``.
    """

    img: ImageFeatures | None
    pcd: PointFeatures | None
