"""Point-cloud encoders: packed KPConv operations, KPConv layers and the KPConv-FPN backbone."""

from dmm_align.models.features import PointFeatures, PointPyramid
from dmm_align.models.point.kpconv import (
    KPConv,
    KPConvBlock,
    KPResidualBlock,
    PackedGroupNorm,
    UnaryBlock,
    kernel_points,
)
from dmm_align.models.point.kpconv_fpn import KPConvFPN
from dmm_align.models.point.ops import (
    build_point_pyramid,
    calibrate_neighbors,
    grid_subsample,
    radius_neighbors,
)

__all__ = [
    "KPConv",
    "KPConvBlock",
    "KPConvFPN",
    "KPResidualBlock",
    "PackedGroupNorm",
    "PointFeatures",
    "PointPyramid",
    "UnaryBlock",
    "build_point_pyramid",
    "calibrate_neighbors",
    "grid_subsample",
    "kernel_points",
    "radius_neighbors",
]
