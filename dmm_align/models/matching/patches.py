"""Patches of the coarse level and their ground truth.

Image side: the network image is tiled into ``patch_size`` x ``patch_size`` patches; each patch's fine
pixels are the fine-map cells inside it. Point side: every fine point joins its nearest node; a node's
patch is its ``patch_points`` nearest members (2D3D-MATR: 128), and nodes with few members are masked.

Ground truth follows the PIR definition of the reference protocol: a fine pixel and a fine point
*correspond* when, under the GT pose, they are within ``distance_3d`` (3.75 cm) in 3D (the pixel lifted
with the query depth) and within ``distance_2d`` (8 px) in the original image. A patch pair is a GT pair
when it has overlap on both sides. Query depth is used only here, for supervision and evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from dmm_align.geometry import apply_transform, backproject, inverse_transform, project
from dmm_align.models.features import ImageFeatures, PointFeatures
from dmm_align.models.point.ops import radius_neighbors
from dmm_align.types import PairBatch

__all__ = [
    "ImagePatches",
    "PointPatches",
    "PatchOverlaps",
    "FinePixelGeometry",
    "image_patches",
    "point_patches",
    "network_to_original",
    "fine_pixel_geometry",
    "patch_overlaps",
    "local_correspondence_mask",
    "ground_truth_from_mask",
    "pixel_point_correspondences",
    "PointPixelMatches",
    "point_pixel_matches",
]


@dataclass(frozen=True)
class ImagePatches:
    """The image patch grid of a batch.

    Attributes:
        grid: (H_p, W_p) patches per column / row.
        fine_index: (M_p, m) flat fine-map cell index of each patch's fine pixels.
        pixels_net: (H_f * W_f, 2) network-resolution (x, y) of every fine cell.
        centers_net: (M_p, 2) network-resolution (x, y) of every patch centre.
    """

    grid: tuple[int, int]
    fine_index: Tensor
    pixels_net: Tensor
    centers_net: Tensor

    @property
    def num_patches(self) -> int:
        return int(self.fine_index.shape[0])


@dataclass(frozen=True)
class PointPatches:
    """Node patches of a batch (packed over samples, like the nodes).

    Attributes:
        index: (N_c, k) fine-point indices of each node's patch, nearest first, padded with N_f.
        mask: (N_c, k) real entries of ``index``.
        node_valid: (N_c,) nodes with more than ``min_points`` members.
        node_of_point: (N_f,) the node each fine point joined (-1 for none).
    """

    index: Tensor
    mask: Tensor
    node_valid: Tensor
    node_of_point: Tensor


@dataclass(frozen=True)
class PatchOverlaps:
    """Ground-truth patch pairs of one sample (sparse).

    Attributes:
        img_patch: (G,) image patch of each GT pair.
        node: (G,) node (index within the sample) of each GT pair.
        overlap: (G,) geometric mean of the pixel-side and point-side overlap ratios, in (0, 1].
    """

    img_patch: Tensor
    node: Tensor
    overlap: Tensor


def image_patches(img_feats: ImageFeatures, image_hw: tuple[int, int], patch_size: int) -> ImagePatches:
    """Tiles a network image of size ``image_hw`` into patches and lists their fine cells."""
    height, width = image_hw
    stride_f = img_feats.stride_f
    if height % patch_size or width % patch_size or patch_size % stride_f:
        raise ValueError(
            f"image {height}x{width} must be divisible by patch_size {patch_size}, itself divisible by the "
            f"fine stride {stride_f}"
        )
    device = img_feats.feats_f.device
    h_f, w_f = img_feats.feats_f.shape[-2:]
    cells = patch_size // stride_f
    grid = (height // patch_size, width // patch_size)
    rows = torch.arange(grid[0], device=device)[:, None, None, None] * cells + torch.arange(cells, device=device)[None, None, :, None]
    cols = torch.arange(grid[1], device=device)[None, :, None, None] * cells + torch.arange(cells, device=device)[None, None, None, :]
    fine_index = (rows * w_f + cols).reshape(grid[0] * grid[1], cells * cells)
    fine_rows, fine_cols = torch.meshgrid(torch.arange(h_f, device=device), torch.arange(w_f, device=device), indexing="ij")
    pixels_net = torch.stack([fine_cols.reshape(-1), fine_rows.reshape(-1)], dim=-1).float() * stride_f
    centers = pixels_net[fine_index].mean(dim=1)
    return ImagePatches(grid, fine_index, pixels_net, centers)


def network_to_original(pixels_net: Tensor, image_scale: Tensor) -> Tensor:
    """Network-resolution pixel coordinates -> original resolution (pixel-centre convention).

    Args:
        pixels_net: (*, 2) (x, y).
        image_scale: (2,) network / original size as (sx, sy).
    """
    return (pixels_net + 0.5) / image_scale - 0.5


@torch.no_grad()
def point_patches(pcd_feats: PointFeatures, patch_points: int, min_points: int, search_radius: float) -> PointPatches:
    """Assigns fine points to their nearest node and builds the node patches.

    Args:
        pcd_feats: point features (nodes = coarse points, members = fine points).
        patch_points: k, points per patch.
        min_points: nodes with at most this many members are masked (2D3D-MATR: 5).
        search_radius: a point farther than this from every node joins none.
    """
    points_f, points_c = pcd_feats.points_f, pcd_feats.points_c
    num_f, num_c = points_f.shape[0], points_c.shape[0]
    nearest = radius_neighbors(points_f, pcd_feats.lengths_f, points_c, pcd_feats.lengths_c, search_radius, 1)[:, 0]
    assigned = nearest < num_c
    node_of_point = torch.where(assigned, nearest, torch.full_like(nearest, -1))
    distance = torch.where(
        assigned, (points_f - points_c[nearest.clamp(max=num_c - 1)]).norm(dim=-1), torch.full_like(points_f[:, 0], float("inf"))
    )
    point_ids = torch.nonzero(assigned).squeeze(1)
    by_distance = point_ids[torch.argsort(distance[point_ids], stable=True)]
    ordered = by_distance[torch.argsort(nearest[by_distance], stable=True)]
    nodes = nearest[ordered]
    counts = torch.bincount(nodes, minlength=num_c)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(ordered.shape[0], device=ordered.device) - starts[nodes]
    keep = rank < patch_points
    index = torch.full((num_c, patch_points), num_f, dtype=torch.long, device=points_f.device)
    index[nodes[keep], rank[keep]] = ordered[keep]
    mask = index < num_f
    return PointPatches(index, mask, counts > min_points, node_of_point)


@dataclass(frozen=True)
class FinePixelGeometry:
    """Fine pixels of one sample lifted with the query depth (for ground truth only).

    Attributes:
        pixels: (H_f * W_f, 2) original-resolution (x, y).
        points_cloud: (H_f * W_f, 3) lifted into the cloud frame with the GT pose.
        valid: (H_f * W_f,) pixels with valid depth.
    """

    pixels: Tensor
    points_cloud: Tensor
    valid: Tensor


def fine_pixel_geometry(batch: PairBatch, index: int, patches: ImagePatches, max_depth: float = 6.0) -> FinePixelGeometry:
    """Lifts sample ``index``'s fine pixels with its query depth into the cloud frame (GT pose)."""
    pixels = network_to_original(patches.pixels_net, batch.image_scale[index])
    depth_map = batch.depth[index]
    height, width = depth_map.shape
    cols = pixels[:, 0].round().long().clamp(0, width - 1)
    rows = pixels[:, 1].round().long().clamp(0, height - 1)
    depth = depth_map[rows, cols]
    valid = (depth > 0) & (depth <= max_depth)
    lifted = backproject(pixels, depth, batch.intrinsics[index])
    return FinePixelGeometry(pixels, apply_transform(lifted, inverse_transform(batch.cloud_to_image[index])), valid)


def _projected(points: Tensor, batch: PairBatch, index: int) -> Tensor:
    pixels, _ = project(apply_transform(points, batch.cloud_to_image[index]), batch.intrinsics[index])
    return pixels



@dataclass(frozen=True)
class PointPixelMatches:
    """One sample's GT correspondences over the whole image (:func:`pixel_point_correspondences`).

    The coarse ground truth (:func:`patch_overlaps`) and the fine descriptor loss read the same matches;
    computed once per sample, they are handed from the one to the other.

    Attributes:
        cells: (K,) flat fine-map cell of each correspondence.
        points: (K,) its point index within the sample.
        projected: (N, 2) the sample's fine points projected with the GT pose (original pixels).
        distance_3d, distance_2d: the thresholds they were found with (metres, original pixels).
    """

    cells: Tensor
    points: Tensor
    projected: Tensor
    distance_3d: float
    distance_2d: float

    def found_with(self, distance_3d: float, distance_2d: float) -> bool:
        """Whether these are the matches of the thresholds ``distance_3d`` and ``distance_2d``."""
        return (self.distance_3d, self.distance_2d) == (float(distance_3d), float(distance_2d))


@torch.no_grad()
def point_pixel_matches(
    batch: PairBatch,
    index: int,
    geometry: FinePixelGeometry,
    points_f: Tensor,
    distance_3d: float = 0.0375,
    distance_2d: float = 8.0,
) -> PointPixelMatches:
    """The :class:`PointPixelMatches` of sample ``index``: points_f (N, 3) its fine points."""
    projected = _projected(points_f, batch, index)
    cells, points = pixel_point_correspondences(geometry, points_f, projected, distance_3d, distance_2d)
    return PointPixelMatches(cells, points, projected, float(distance_3d), float(distance_2d))

@torch.no_grad()
def patch_overlaps(
    batch: PairBatch,
    index: int,
    patches: ImagePatches,
    geometry: FinePixelGeometry,
    points_f: Tensor,
    node_of_point: Tensor,
    num_nodes: int,
    distance_3d: float = 0.0375,
    distance_2d: float = 8.0,
    matches: PointPixelMatches | None = None,
) -> PatchOverlaps:
    """GT patch pairs of one sample, with their overlap ratios.

    Args:
        batch: the batch.
        index: the sample.
        patches: the image patch grid.
        geometry: the sample's lifted fine pixels.
        points_f: (N, 3) the sample's fine points.
        node_of_point: (N,) node of each fine point within the sample (-1 for none).
        num_nodes: nodes of the sample.
        distance_3d, distance_2d: correspondence thresholds (metres, original pixels).
        matches: the sample's :func:`point_pixel_matches` at these thresholds, found here when None.
    """
    device = points_f.device
    num_patches = patches.num_patches
    patch_of_cell = torch.empty(patches.pixels_net.shape[0], dtype=torch.long, device=device)
    patch_of_cell[patches.fine_index.reshape(-1)] = torch.arange(num_patches, device=device).repeat_interleave(patches.fine_index.shape[1])
    valid_cells = torch.nonzero(geometry.valid).squeeze(1)
    lifted = geometry.points_cloud[valid_cells]
    one = torch.ones(1, dtype=torch.long, device=device)
    count_pt = torch.zeros(num_nodes * num_patches, device=device)
    count_px = torch.zeros(num_nodes * num_patches, device=device)
    if len(valid_cells) and len(points_f):
        if matches is None or not matches.found_with(distance_3d, distance_2d):
            matches = point_pixel_matches(batch, index, geometry, points_f, distance_3d, distance_2d)
        projected = matches.projected
        # points -> nearest lifted pixel
        cells, point_ids = matches.cells, matches.points
        assigned = node_of_point[point_ids] >= 0
        keys = node_of_point[point_ids[assigned]] * num_patches + patch_of_cell[cells[assigned]]
        count_pt.index_add_(0, keys, torch.ones_like(keys, dtype=count_pt.dtype))
        # lifted pixels -> nearest point
        nn_pt = radius_neighbors(lifted, one * len(lifted), points_f, one * len(points_f), distance_3d, 1)[:, 0]
        hit = nn_pt < len(points_f)
        hit_pt = nn_pt.clamp(max=len(points_f) - 1)
        hit &= node_of_point[hit_pt] >= 0
        hit &= (projected[hit_pt] - geometry.pixels[valid_cells]).norm(dim=-1) < distance_2d
        keys = node_of_point[hit_pt[hit]] * num_patches + patch_of_cell[valid_cells[hit]]
        count_px.index_add_(0, keys, torch.ones_like(keys, dtype=count_px.dtype))
    points_per_node = torch.bincount(node_of_point[node_of_point >= 0], minlength=num_nodes).clamp(min=1)
    cells_per_patch = torch.full((num_patches,), patches.fine_index.shape[1], device=device)
    ratio_pt = count_pt.view(num_nodes, num_patches) / points_per_node[:, None]
    ratio_px = count_px.view(num_nodes, num_patches) / cells_per_patch[None, :]
    overlap = torch.sqrt(ratio_pt * ratio_px)
    node, img_patch = torch.nonzero(overlap > 0, as_tuple=True)
    return PatchOverlaps(img_patch, node, overlap[node, img_patch])


@torch.no_grad()
def local_correspondence_mask(
    pixels: Tensor,
    pixel_points: Tensor,
    pixel_valid: Tensor,
    points: Tensor,
    points_projected: Tensor,
    point_mask: Tensor,
    distance_3d: float = 0.0375,
    distance_2d: float = 8.0,
) -> tuple[Tensor, Tensor]:
    """Which pixel-point entries of each patch pair correspond under the GT pose.

    An entry (i, j) corresponds when pixel i (lifted with the query depth) lies within ``distance_3d`` of
    point j in 3D and point j projects within ``distance_2d`` of pixel i. A patch pair with any such entry
    is a correct pair by the reference PIR definition (2D3D-MATR's 7-Scenes ``utils.py``: the nearest
    neighbour is searched inside the candidate pair, not over the whole image or cloud).

    Args:
        pixels: (P, m, 2) original-resolution fine pixels.
        pixel_points: (P, m, 3) the pixels lifted into the cloud frame.
        pixel_valid: (P, m) pixels with valid depth.
        points: (P, n, 3) patch points.
        points_projected: (P, n, 2) the points projected with the GT pose.
        point_mask: (P, n) real patch points.

    Returns:
        mask: (P, m, n) corresponding entries.
        dist_3d: (P, m, n) their 3D distances (metres).
    """
    dist_3d = torch.cdist(pixel_points, points)
    dist_2d = torch.cdist(pixels, points_projected)
    mask = (dist_3d < distance_3d) & (dist_2d < distance_2d) & pixel_valid[:, :, None] & point_mask[:, None, :]
    return mask, dist_3d


@torch.no_grad()
def ground_truth_from_mask(mask: Tensor, dist_3d: Tensor, mutual: bool = False) -> tuple[Tensor, Tensor]:
    """GT assignment inside each patch pair from a :func:`local_correspondence_mask`: each row's GT column is
    its nearest corresponding point, each column's GT row its nearest corresponding pixel (3D distance).

    Fine pixels are denser than points (at the ``cpu`` scale about three pixels per point spacing), so
    several rows can share a column; with ``mutual`` only mutual nearest neighbours count (one-to-one, as
    SuperGlue's keypoints), which labels the neighbours of a matched pixel unmatched although their point
    lies within the thresholds.

    Args:
        mask: (P, m, n) corresponding entries.
        dist_3d: (P, m, n) 3D distances.
        mutual: keep only mutual nearest neighbours.

    Returns:
        gt_col: (P, m) the GT column of each row, n for none.
        gt_row: (P, n) the GT row of each column, m for none.
    """
    num_rows, num_cols = mask.shape[1:]
    dist = torch.where(mask, dist_3d, torch.full_like(dist_3d, float("inf")))
    best_col = dist.argmin(dim=2)
    best_row = dist.argmin(dim=1)
    has_col = torch.isfinite(dist.min(dim=2).values)
    has_row = torch.isfinite(dist.min(dim=1).values)
    if mutual:
        rows = torch.arange(num_rows, device=mask.device)[None].expand_as(best_col)
        has_col = has_col & (best_row.gather(1, best_col) == rows)
        cols = torch.arange(num_cols, device=mask.device)[None].expand_as(best_row)
        has_row = has_row & (best_col.gather(1, best_row) == cols)
    gt_col = torch.where(has_col, best_col, torch.full_like(best_col, num_cols))
    gt_row = torch.where(has_row, best_row, torch.full_like(best_row, num_rows))
    return gt_col, gt_row


@torch.no_grad()
def pixel_point_correspondences(
    geometry: FinePixelGeometry,
    points_f: Tensor,
    points_projected: Tensor,
    distance_3d: float = 0.0375,
    distance_2d: float = 8.0,
) -> tuple[Tensor, Tensor]:
    """GT correspondences of one sample over the whole image: each fine point and its nearest lifted fine
    pixel, when within ``distance_3d`` in 3D and ``distance_2d`` in the original image.

    Args:
        geometry: the sample's lifted fine pixels.
        points_f: (N, 3) the sample's fine points.
        points_projected: (N, 2) the points projected with the GT pose (original pixels).

    Returns:
        cells: (K,) flat fine-map cell of each correspondence.
        points: (K,) its point index within the sample.
    """
    device = points_f.device
    valid_cells = torch.nonzero(geometry.valid).squeeze(1)
    if not len(valid_cells) or not len(points_f):
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, empty
    one = torch.ones(1, dtype=torch.long, device=device)
    lifted = geometry.points_cloud[valid_cells]
    nearest = radius_neighbors(points_f, one * len(points_f), lifted, one * len(lifted), distance_3d, 1)[:, 0]
    hit = nearest < len(lifted)
    cells = valid_cells[nearest.clamp(max=len(lifted) - 1)]
    hit &= (points_projected - geometry.pixels[cells]).norm(dim=-1) < distance_2d
    point_ids = torch.nonzero(hit).squeeze(1)
    return cells[point_ids], point_ids
