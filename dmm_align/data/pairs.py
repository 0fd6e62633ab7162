"""Image / point-cloud pair construction, shared by every dataset built from raw RGB-D frames.

A *fragment* is the fusion of ``fragment_frames`` consecutive frames, expressed in the camera coordinates
of its first frame and voxelized. A *query* is a frame of the same sequence from a window outside the
fragment. The pair's **overlap** is the share of the query's valid-depth pixels whose lifted point has a
fragment point within ``overlap_distance`` (3.75 cm) under the ground-truth pose; pairs below
``min_overlap`` are dropped. The ground truth ``cloud_to_image`` maps fragment coordinates to the query
camera: ``inv(pose_query) @ pose_first``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from dmm_align.data.errors import DataError
from dmm_align.data.frames import Frame, read_depth

__all__ = [
    "PairParams",
    "PairCandidate",
    "fragment_starts",
    "query_candidates",
    "lift_depth",
    "fuse_fragment",
    "frustum_share",
    "measure_overlap",
]


@dataclass(frozen=True)
class PairParams:
    """Parameters of the pair construction (all of them enter the cache key).

    Attributes:
        fragment_frames: N, frames fused into one fragment.
        fragment_stride: frames between fragment starts (None: N, non-overlapping fragments).
        query_window: frames before and after the fragment searched for queries (None: 2N).
        query_stride: every s-th frame of the window is a candidate.
        voxel_size: fragment voxel grid, metres.
        fusion_pixel_stride: pixel step when lifting fragment frames (the voxel grid is far coarser).
        max_depth: depth beyond this (metres) is ignored.
        depth_scale: raw depth units per metre.
        overlap_distance: a query point overlaps when a fragment point is this close, metres.
        overlap_pixel_stride: pixel step when measuring overlap.
        min_overlap: pairs below are dropped (None keeps all).
        min_frustum_share: pose-only pre-filter: candidates whose query frustum sees less than this share
            of the fragment are not measured.
        min_fragment_points: a fragment with fewer points is an error (or skipped).
    """

    fragment_frames: int = 25
    fragment_stride: int | None = None
    query_window: int | None = None
    query_stride: int = 5
    voxel_size: float = 0.025
    fusion_pixel_stride: int = 2
    max_depth: float = 6.0
    depth_scale: float = 1000.0
    overlap_distance: float = 0.0375
    overlap_pixel_stride: int = 2
    min_overlap: float | None = 0.5
    min_frustum_share: float = 0.1
    min_fragment_points: int = 100

    def __post_init__(self) -> None:
        if self.fragment_frames < 1 or self.query_stride < 1:
            raise DataError(None, "data.pairs.fragment_frames and data.pairs.query_stride must be >= 1")

    @property
    def stride(self) -> int:
        return self.fragment_stride or self.fragment_frames

    @property
    def window(self) -> int:
        return self.fragment_frames * 2 if self.query_window is None else self.query_window

    def key(self) -> str:
        """A short stable hash of the parameters."""
        return hashlib.sha1(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class PairCandidate:
    """A fragment and a query frame, by position in the sequence's frame list."""

    fragment: tuple[int, ...]
    query: int


def fragment_starts(frame_numbers: list[int], params: PairParams) -> list[int]:
    """First frame numbers of the fragments of a sequence part: every ``stride``-th number from its first
    frame, while a whole fragment fits before its last. On frame numbers, not list positions, so a frame
    skipped as bad drops the fragments that hold it and shifts no other fragment.

    Args:
        frame_numbers: the part's frame numbers, ascending (gaps where frames were skipped).
    """
    if not frame_numbers:
        return []
    first, last = frame_numbers[0], frame_numbers[-1]
    return list(range(first, last - params.fragment_frames + 2, params.stride))


def query_candidates(start: int, first: int, last: int, params: PairParams) -> list[int]:
    """Query frame numbers in the windows before and after the fragment starting at frame ``start``, every
    s-th frame, within the part's frames ``first`` .. ``last`` (the caller drops numbers it has no frame for)."""
    end = start + params.fragment_frames
    before = range(start - params.query_stride, max(first - 1, start - params.window - 1), -params.query_stride)
    after = range(end, min(last + 1, end + params.window), params.query_stride)
    return sorted(i for i in (*before, *after) if first <= i <= last)


def lift_depth(depth: np.ndarray, intrinsics: np.ndarray, pixel_stride: int, max_depth: float) -> np.ndarray:
    """Lifts every ``pixel_stride``-th valid pixel to camera coordinates.

    Args:
        depth: (H, W) metres, 0 invalid.
        intrinsics: (3, 3).
        pixel_stride: step over rows and columns.
        max_depth: farther pixels are dropped.

    Returns:
        (N, 3) float64 points.
    """
    rows, cols = np.mgrid[0 : depth.shape[0] : pixel_stride, 0 : depth.shape[1] : pixel_stride]
    z = depth[rows, cols].astype(np.float64)
    valid = (z > 0) & (z <= max_depth)
    z, rows, cols = z[valid], rows[valid], cols[valid]
    x = (cols - intrinsics[0, 2]) / intrinsics[0, 0] * z
    y = (rows - intrinsics[1, 2]) / intrinsics[1, 1] * z
    return np.stack([x, y, z], axis=1)


def _transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def fuse_fragment(frames: list[Frame], intrinsics: np.ndarray, params: PairParams) -> np.ndarray:
    """Fuses frames into one voxelized cloud in the first frame's camera coordinates.

    Returns:
        (N, 3) float32 points.

    Raises:
        DataError: a depth file is bad, or the fused cloud has fewer than ``min_fragment_points`` points.
    """
    world_to_first = np.linalg.inv(frames[0].pose)
    parts = []
    for frame in frames:
        depth = read_depth(frame.depth_file, params.depth_scale)
        points = lift_depth(depth, intrinsics, params.fusion_pixel_stride, params.max_depth)
        parts.append(_transform(points, world_to_first @ frame.pose))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    points = np.asarray(cloud.voxel_down_sample(params.voxel_size).points, dtype=np.float32)
    if len(points) < params.min_fragment_points:
        raise DataError(
            frames[0].depth_file,
            f"fragment of frames {frames[0].index}-{frames[-1].index} has {len(points)} points after cropping "
            f"to {params.max_depth} m (minimum {params.min_fragment_points})",
        )
    # A canonical order makes the saved cloud independent of open3d's hash-map iteration order.
    return points[np.lexsort(points.T[::-1])]


def frustum_share(
    points: np.ndarray, cloud_to_image: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int], max_depth: float
) -> float:
    """Share of ``points`` (N, 3) that land inside the image, in front of the camera, within ``max_depth``."""
    cam = _transform(points.astype(np.float64), cloud_to_image)
    z = cam[:, 2]
    front = (z > 1e-3) & (z <= max_depth)
    u = intrinsics[0, 0] * cam[:, 0] / np.where(front, z, 1.0) + intrinsics[0, 2]
    v = intrinsics[1, 1] * cam[:, 1] / np.where(front, z, 1.0) + intrinsics[1, 2]
    height, width = image_size
    inside = front & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return float(inside.mean()) if len(points) else 0.0


def measure_overlap(
    query_depth: np.ndarray, intrinsics: np.ndarray, cloud_tree: cKDTree, cloud_to_image: np.ndarray, params: PairParams
) -> float:
    """Share of the query's valid-depth pixels whose lifted point has a fragment point within
    ``overlap_distance`` under the ground-truth pose (pixels sampled every ``overlap_pixel_stride``)."""
    points_cam = lift_depth(query_depth, intrinsics, params.overlap_pixel_stride, params.max_depth)
    if len(points_cam) == 0:
        return 0.0
    points_cloud = _transform(points_cam, np.linalg.inv(cloud_to_image))
    distances, _ = cloud_tree.query(points_cloud, k=1, distance_upper_bound=params.overlap_distance)
    return float(np.isfinite(distances).mean())
