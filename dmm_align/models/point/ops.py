"""Packed point-cloud operations for KPConv: grid subsampling, radius neighbours, the point pyramid.

A batch of clouds is *packed*: ``points`` (sum_b N_b, 3) with ``lengths`` (B,). Neighbour index tensors
are padded with the number of support points N (a shadow index one past the last point), list
neighbours nearest first, and never cross samples. Everything runs under ``torch.no_grad``; nothing is
hard-coded to a device.

Radius search has two backends with the same result (up to the order of exactly tied distances):
``"open3d"`` (``open3d.core.nns.NearestNeighborSearch.hybrid_search``, CPU, fastest there) and ``"grid"``
(pure torch voxel hashing, chunked, runs on any device). ``"auto"`` takes open3d for CPU tensors when it
is importable and the torch grid otherwise. A neighbour is a support point at distance < radius.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from dmm_align.models.features import PointPyramid, PyramidRecipe

__all__ = [
    "SearchBackend",
    "batch_index",
    "grid_subsample",
    "radius_neighbors",
    "neighbor_upper_bound",
    "calibrate_neighbors",
    "build_point_pyramid",
    "build_pyramid_from",
    "gather_padded",
    "gather_rows",
    "local_maxpool",
    "nearest_upsample",
    "knn_interpolate",
]

SearchBackend = Literal["auto", "open3d", "grid"]

# Number of candidate (query, support) pairs the grid backend materializes at once.
_GRID_PAIR_BUDGET = 1 << 22


def batch_index(lengths: Tensor) -> Tensor:
    """Sample index of every packed point.

    Args:
        lengths: (B,) points per sample.

    Returns:
        (sum lengths,) long sample index per point.

    Example:
        >>> batch_index(torch.tensor([2, 1]))
        tensor([0, 0, 1])
    """
    total = int(lengths.sum())
    ids = torch.arange(lengths.shape[0], device=lengths.device)
    return torch.repeat_interleave(ids, lengths.long(), output_size=total)


def _offsets(lengths: Tensor) -> Tensor:
    """(B + 1,) start offsets of each sample."""
    zero = torch.zeros(1, dtype=torch.long, device=lengths.device)
    return torch.cat([zero, torch.cumsum(lengths.long(), 0)])


@torch.no_grad()
def grid_subsample(points: Tensor, lengths: Tensor, voxel_size: float) -> tuple[Tensor, Tensor]:
    """Replaces the points of every occupied voxel by their barycentre, per sample.

    Voxels are ``floor(p / voxel_size)`` cells of a grid anchored at the origin (the reference KPConv grid,
    anchored at ``floor(min / voxel_size) * voxel_size``, is the same grid). Within a sample, barycentres
    come in lexicographic voxel order; sums are accumulated in float64 by an ordered cumulative sum, so
    the result is deterministic on every device.

    Args:
        points: (N, 3) packed points.
        lengths: (B,) points per sample.
        voxel_size: edge of a voxel.

    Returns:
        points_s: (N_s, 3) packed barycentres, same dtype as ``points``.
        lengths_s: (B,) barycentres per sample.
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    num_samples = int(lengths.shape[0])
    if points.shape[0] == 0:
        return points.new_zeros(0, 3), torch.zeros_like(lengths)
    coords = torch.floor(points / voxel_size).long()  # (N, 3)
    coords = coords - coords.min(0).values
    dims = coords.max(0).values + 1  # (3,)
    cells = int(dims.prod())
    if cells * max(num_samples, 1) >= 2**62:
        raise ValueError("grid_subsample: the voxel grid is too large for int64 keys; increase voxel_size")
    keys = ((batch_index(lengths) * dims[0] + coords[:, 0]) * dims[1] + coords[:, 1]) * dims[2] + coords[:, 2]
    unique_keys, inverse, counts = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    order = torch.argsort(inverse, stable=True)
    sums = torch.cumsum(points[order].double(), dim=0)
    sums = torch.cat([sums.new_zeros(1, 3), sums], dim=0)
    ends = torch.cumsum(counts, 0)
    means = (sums[ends] - sums[ends - counts]) / counts[:, None].double()
    sample_of_voxel = torch.div(unique_keys, cells, rounding_mode="floor")
    lengths_s = torch.bincount(sample_of_voxel, minlength=num_samples).to(lengths.dtype)
    return means.to(points.dtype), lengths_s


def _open3d_available() -> bool:
    try:
        import open3d.core  # noqa: F401
    except ImportError:  # pragma: no cover - open3d is a declared dependency
        return False
    return True


def _radius_neighbors_open3d(
    query: Tensor, q_lengths: Tensor, support: Tensor, s_lengths: Tensor, radius: float, max_neighbors: int
) -> Tensor:
    """Open3D hybrid (radius + kNN) search per sample; see :func:`radius_neighbors`."""
    import open3d.core as o3c

    num_support = support.shape[0]
    dtype = torch.float64 if query.dtype == torch.float64 else torch.float32
    query_np = query.detach().to("cpu", dtype).contiguous().numpy()
    support_np = support.detach().to("cpu", dtype).contiguous().numpy()
    q_off = _offsets(q_lengths).tolist()
    s_off = _offsets(s_lengths).tolist()
    out = np.full((query.shape[0], max_neighbors), num_support, dtype=np.int64)
    for b in range(int(q_lengths.shape[0])):
        q0, q1, s0, s1 = q_off[b], q_off[b + 1], s_off[b], s_off[b + 1]
        if q1 == q0 or s1 == s0:
            continue
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(support_np[s0:s1]))
        if max_neighbors == 1:
            # the nearest point, then the radius: a kd-tree query, where the hybrid index scans every support
            # point of its radius-sized cells (the patches' and the upsampling's wide radii cover most of a cloud)
            if not nns.knn_index():
                raise RuntimeError("open3d knn_index failed")
            indices, sq_distances = nns.knn_search(o3c.Tensor(query_np[q0:q1]), 1)
            inside = sq_distances.numpy() < radius * radius
            out[q0:q1] = np.where(inside, indices.numpy() + s0, num_support)
            continue
        if not nns.hybrid_index(radius):
            raise RuntimeError("open3d hybrid_index failed")
        indices, _, _ = nns.hybrid_search(o3c.Tensor(query_np[q0:q1]), radius, max_neighbors)
        indices = indices.numpy()
        out[q0:q1] = np.where(indices >= 0, indices + s0, num_support)
    return torch.from_numpy(out).to(query.device)


def _radius_neighbors_grid(
    query: Tensor, q_lengths: Tensor, support: Tensor, s_lengths: Tensor, radius: float, max_neighbors: int
) -> Tensor:
    """Torch voxel-hash radius search (cells of edge ``radius``, 27-cell stencil); see radius_neighbors."""
    device = query.device
    num_query, num_support = query.shape[0], support.shape[0]
    out = torch.full((num_query, max_neighbors), num_support, dtype=torch.long, device=device)
    if num_query == 0 or num_support == 0:
        return out
    q_batch, s_batch = batch_index(q_lengths), batch_index(s_lengths)
    origin = torch.minimum(query.min(0).values, support.min(0).values)
    # +1 keeps the stencil offset -1 non-negative; dims = max + 2 leaves room for the offset +1.
    q_cells = torch.floor((query - origin) / radius).long() + 1
    s_cells = torch.floor((support - origin) / radius).long() + 1
    dims = torch.maximum(q_cells.max(0).values, s_cells.max(0).values) + 2  # (3,)
    if int(dims.prod()) * int(q_lengths.shape[0]) >= 2**62:
        raise ValueError("radius_neighbors: search grid too large for int64 keys; use backend='open3d'")

    def cell_key(batch: Tensor, cells: Tensor) -> Tensor:
        return ((batch * dims[0] + cells[..., 0]) * dims[1] + cells[..., 1]) * dims[2] + cells[..., 2]

    s_keys = cell_key(s_batch, s_cells)
    s_keys_sorted, s_order = torch.sort(s_keys)
    offsets = torch.stack(
        torch.meshgrid(*[torch.arange(-1, 2, device=device)] * 3, indexing="ij"), dim=-1
    ).view(27, 3)
    stencil = cell_key(q_batch[:, None], q_cells[:, None, :] + offsets)  # (M, 27)
    starts = torch.searchsorted(s_keys_sorted, stencil, side="left")  # (M, 27)
    counts = torch.searchsorted(s_keys_sorted, stencil, side="right") - starts  # (M, 27)
    per_query = counts.sum(1)  # (M,)
    sq_radius = radius * radius

    # chunks of queries whose candidate pairs fit the budget
    cumulative = torch.cumsum(per_query, 0).tolist()
    chunk_start = 0
    while chunk_start < num_query:
        base = cumulative[chunk_start - 1] if chunk_start > 0 else 0
        chunk_end = chunk_start + 1
        # grow the chunk while it fits (at least one query per chunk)
        lo, hi = chunk_start + 1, num_query
        while lo <= hi:
            mid = (lo + hi) // 2
            if cumulative[mid - 1] - base <= _GRID_PAIR_BUDGET:
                chunk_end, lo = mid, mid + 1
            else:
                hi = mid - 1
        _grid_chunk(
            query[chunk_start:chunk_end],
            support,
            starts[chunk_start:chunk_end],
            counts[chunk_start:chunk_end],
            s_order,
            sq_radius,
            out[chunk_start:chunk_end],
        )
        chunk_start = chunk_end
    return out


def _grid_chunk(
    query: Tensor,
    support: Tensor,
    starts: Tensor,
    counts: Tensor,
    s_order: Tensor,
    sq_radius: float,
    out: Tensor,
) -> None:
    """Fills ``out`` (a view, (m, K)) with the nearest in-radius candidates of one chunk of queries."""
    device = query.device
    flat_counts = counts.reshape(-1)  # (m * 27,)
    total = int(flat_counts.sum())
    if total == 0:
        return
    segment_ids = torch.arange(flat_counts.shape[0], device=device)
    segment = torch.repeat_interleave(segment_ids, flat_counts, output_size=total)  # (P,) (query, cell) pair
    segment_start = torch.cumsum(flat_counts, 0) - flat_counts
    position = starts.reshape(-1)[segment] + (torch.arange(total, device=device) - segment_start[segment])
    pair_support = s_order[position]  # (P,)
    pair_query = torch.div(segment, 27, rounding_mode="floor")  # (P,)
    sq_dist = (query[pair_query] - support[pair_support]).pow(2).sum(-1)
    inside = sq_dist < sq_radius
    pair_query, pair_support, sq_dist = pair_query[inside], pair_support[inside], sq_dist[inside]
    if pair_query.numel() == 0:
        return
    # sort by (query, distance): distance first, then a stable sort by query
    by_dist = torch.argsort(sq_dist, stable=True)
    by_query = torch.argsort(pair_query[by_dist], stable=True)
    order = by_dist[by_query]
    pair_query, pair_support = pair_query[order], pair_support[order]
    found = torch.bincount(pair_query, minlength=query.shape[0])
    first = torch.cumsum(found, 0) - found
    rank = torch.arange(pair_query.shape[0], device=device) - first[pair_query]
    keep = rank < out.shape[1]
    out[pair_query[keep], rank[keep]] = pair_support[keep]


@torch.no_grad()
def radius_neighbors(
    query: Tensor,
    q_lengths: Tensor,
    support: Tensor,
    s_lengths: Tensor,
    radius: float,
    max_neighbors: int,
    backend: SearchBackend = "auto",
) -> Tensor:
    """Nearest support points within ``radius`` of every query, capped, within the same sample.

    Args:
        query: (M, 3) packed query points.
        q_lengths: (B,) queries per sample.
        support: (N, 3) packed support points.
        s_lengths: (B,) support points per sample.
        radius: search radius (strict: distance < radius).
        max_neighbors: the cap K; the K nearest neighbours are kept.
        backend: ``"auto"``, ``"open3d"`` or ``"grid"`` (see the module docstring).

    Returns:
        (M, K) long global support indices, nearest first, padded with N.
    """
    if q_lengths.shape != s_lengths.shape:
        raise ValueError(f"q_lengths {tuple(q_lengths.shape)} and s_lengths {tuple(s_lengths.shape)} differ")
    if max_neighbors < 1:
        raise ValueError(f"max_neighbors must be >= 1, got {max_neighbors}")
    if backend == "auto":
        backend = "open3d" if query.device.type == "cpu" and _open3d_available() else "grid"
    if backend == "open3d":
        return _radius_neighbors_open3d(query, q_lengths, support, s_lengths, radius, max_neighbors)
    if backend == "grid":
        return _radius_neighbors_grid(query, q_lengths, support, s_lengths, radius, max_neighbors)
    raise ValueError(f"unknown radius search backend {backend!r}; known: auto, open3d, grid")


def _level_voxel_sizes(num_stages: int, voxel_size: float) -> list[float]:
    return [voxel_size * 2**i for i in range(num_stages)]


def _subsample_levels(
    points: Tensor, lengths: Tensor, num_stages: int, voxel_size: float, voxelize_input: bool
) -> tuple[list[Tensor], list[Tensor]]:
    """Level i > 0 is level i - 1 subsampled at ``voxel_size * 2**i`` (level 0 raw unless voxelized)."""
    points_list, lengths_list = [], []
    for level, size in enumerate(_level_voxel_sizes(num_stages, voxel_size)):
        if level > 0 or voxelize_input:
            points, lengths = grid_subsample(points, lengths, size)
        points_list.append(points)
        lengths_list.append(lengths)
    return points_list, lengths_list


def neighbor_upper_bound(radius_factor: float) -> int:
    """Reference upper bound on the neighbours within ``radius_factor`` voxels of a grid-subsampled cloud."""
    return int(math.ceil(4.0 / 3.0 * math.pi * (radius_factor + 1.0) ** 3))


@torch.no_grad()
def calibrate_neighbors(
    clouds: Iterable[Tensor | np.ndarray],
    num_stages: int,
    voxel_size: float,
    radius_factor: float,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    voxelize_input: bool = False,
    backend: SearchBackend = "auto",
) -> list[int]:
    """Per-level neighbour caps from data, as KPConv / GeoTransformer calibrate them.

    Builds the pyramid of each cloud (as a batch of one), accumulates a histogram of the neighbour counts
    per level (counts clipped at :func:`neighbor_upper_bound`), stops once every level has more than
    ``sample_threshold`` points in its histogram, and returns per level the smallest cap that covers at
    least ``keep_ratio`` of the points' neighbourhoods in full.

    Args:
        clouds: iterable of (N, 3) clouds (tensors or arrays), e.g. ``(s.points for s in dataset)``.
        num_stages: pyramid levels.
        voxel_size: level-0 voxel size.
        radius_factor: neighbourhood radius in voxels (the level-i radius is ``radius_factor *
            voxel_size * 2**i``).
        keep_ratio: fraction of neighbourhoods to keep untruncated.
        sample_threshold: points per level after which calibration stops.
        voxelize_input: voxelize level 0 too (as :func:`build_point_pyramid`).
        backend: radius search backend.

    Returns:
        num_stages caps, each >= 1.
    """
    if not 0.0 < keep_ratio <= 1.0:
        raise ValueError(f"keep_ratio must be in (0, 1], got {keep_ratio}")
    bound = neighbor_upper_bound(radius_factor)
    histograms = np.zeros((num_stages, bound + 1), dtype=np.int64)
    for cloud in clouds:
        points = (cloud if isinstance(cloud, Tensor) else torch.from_numpy(np.asarray(cloud))).float()
        lengths = torch.tensor([points.shape[0]], device=points.device)
        points_list, lengths_list = _subsample_levels(points, lengths, num_stages, voxel_size, voxelize_input)
        for level, (level_points, level_lengths) in enumerate(zip(points_list, lengths_list, strict=True)):
            radius = radius_factor * voxel_size * 2**level
            neighbors = radius_neighbors(
                level_points, level_lengths, level_points, level_lengths, radius, bound, backend
            )
            counts = (neighbors < level_points.shape[0]).sum(1).cpu().numpy()
            histograms[level] += np.bincount(counts, minlength=bound + 1)[: bound + 1]
        if histograms.sum(1).min() > sample_threshold:
            break
    totals = histograms.sum(1, keepdims=True)
    if totals.min() == 0:
        raise ValueError("calibrate_neighbors: no points reached some level; pass more or larger clouds")
    cumulative = np.cumsum(histograms, axis=1)
    limits = (cumulative < keep_ratio * totals).sum(1)
    return [max(int(limit), 1) for limit in limits]


@torch.no_grad()
def build_point_pyramid(
    points: Tensor,
    lengths: Tensor,
    num_stages: int,
    voxel_size: float,
    radius_factor: float,
    neighbor_limits: Sequence[int],
    upsample_neighbors: int = 1,
    voxelize_input: bool = False,
    backend: SearchBackend = "auto",
) -> PointPyramid:
    """Builds the multi-level point graph of a packed batch (the reference ``precompute_data``).

    Level i has voxel size ``voxel_size * 2**i`` (level 0 is the input as given unless ``voxelize_input``)
    and radius ``radius_factor * voxel_size * 2**i``.

    Args:
        points: (N, 3) packed points.
        lengths: (B,) points per sample.
        num_stages: number of levels L.
        voxel_size: level-0 voxel size.
        radius_factor: neighbourhood radius in voxels.
        neighbor_limits: L neighbour caps (see :func:`calibrate_neighbors`).
        upsample_neighbors: neighbours kept in the upsampling graph (1 = nearest).
        voxelize_input: grid-subsample level 0 at ``voxel_size``.
        backend: radius search backend.

    Returns:
        The :class:`PointPyramid`.
    """
    limits = [int(limit) for limit in neighbor_limits]
    if len(limits) != num_stages:
        raise ValueError(f"neighbor_limits has {len(limits)} entries for {num_stages} stages")
    points_list, lengths_list = _subsample_levels(points, lengths, num_stages, voxel_size, voxelize_input)
    radii = [radius_factor * size for size in _level_voxel_sizes(num_stages, voxel_size)]
    neighbors, subsampling, upsampling = [], [], []
    for level in range(num_stages):
        cur_points, cur_lengths = points_list[level], lengths_list[level]
        radius, limit = radii[level], limits[level]
        neighbors.append(
            radius_neighbors(cur_points, cur_lengths, cur_points, cur_lengths, radius, limit, backend)
        )
        if level + 1 < num_stages:
            sub_points, sub_lengths = points_list[level + 1], lengths_list[level + 1]
            subsampling.append(
                radius_neighbors(sub_points, sub_lengths, cur_points, cur_lengths, radius, limit, backend)
            )
            upsampling.append(
                radius_neighbors(
                    cur_points, cur_lengths, sub_points, sub_lengths, 2.0 * radius, upsample_neighbors,
                    backend,
                )
            )
    return PointPyramid(
        points=tuple(points_list),
        lengths=tuple(lengths_list),
        neighbors=tuple(neighbors),
        subsampling=tuple(subsampling),
        upsampling=tuple(upsampling),
        voxel_sizes=tuple(_level_voxel_sizes(num_stages, voxel_size)),
        radii=tuple(radii),
        recipe=PyramidRecipe(num_stages, float(voxel_size), float(radius_factor), tuple(limits),
                             int(upsample_neighbors), bool(voxelize_input), backend),
    )


def build_pyramid_from(recipe: PyramidRecipe, points: Tensor, lengths: Tensor) -> PointPyramid:
    """:func:`build_point_pyramid` of a packed batch with the arguments of ``recipe``."""
    return build_point_pyramid(
        points, lengths, recipe.num_stages, recipe.voxel_size, recipe.radius_factor, recipe.neighbor_limits,
        upsample_neighbors=recipe.upsample_neighbors, voxelize_input=recipe.voxelize_input,
        backend=recipe.backend,  # type: ignore[arg-type]
    )


def gather_padded(feats: Tensor, indices: Tensor, pad_value: float = 0.0) -> Tensor:
    """Gathers rows with a padding row appended at index N.

    Args:
        feats: (N, C) rows.
        indices: (M, K) indices in [0, N].
        pad_value: value of the padding row.

    Returns:
        (M, K, C) gathered rows.
    """
    padded = torch.cat([feats, feats.new_full((1, feats.shape[1]), pad_value)], dim=0)
    return gather_rows(padded, indices)


def gather_rows(feats: Tensor, indices: Tensor) -> Tensor:
    """``feats[indices]`` for any index shape, by ``index_select``.

    The same values as advanced indexing, with a faster gradient on CPU: ``index_select`` backpropagates by
    ``index_add_``, advanced indexing by an accumulating ``index_put_`` that sorts the indices first (2-3x
    slower for a KPConv's (M, H) neighbour gather).

    Args:
        feats: (N, C) rows.
        indices: (...) indices in [0, N).

    Returns:
        (..., C) gathered rows.
    """
    return feats.index_select(0, indices.reshape(-1)).reshape(*indices.shape, feats.shape[1])


def local_maxpool(feats: Tensor, indices: Tensor) -> Tensor:
    """Max over neighbour features (padding counts as a zero feature, as in the reference).

    Args:
        feats: (N, C) support features.
        indices: (M, K) neighbour indices padded with N.

    Returns:
        (M, C) pooled features.
    """
    return gather_padded(feats, indices).max(dim=1).values


def nearest_upsample(feats: Tensor, indices: Tensor) -> Tensor:
    """Copies the feature of the nearest support point.

    Args:
        feats: (N, C) support features.
        indices: (M, K) upsampling indices, nearest first, padded with N.

    Returns:
        (M, C) upsampled features (zero where a query has no support point in range).
    """
    return gather_padded(feats, indices[:, :1])[:, 0]


def knn_interpolate(
    q_points: Tensor, s_points: Tensor, s_feats: Tensor, indices: Tensor, eps: float = 1e-8
) -> Tensor:
    """Inverse squared-distance interpolation over the upsampling neighbours (2D3D-MATR's decoder).

    Args:
        q_points: (M, 3) query points.
        s_points: (N, 3) support points.
        s_feats: (N, C) support features.
        indices: (M, K) upsampling indices padded with N.
        eps: added to the squared distances.

    Returns:
        (M, C) interpolated features.
    """
    valid = (indices < s_points.shape[0]).to(s_feats.dtype)  # (M, K)
    knn_points = gather_padded(s_points, indices)  # (M, K, 3)
    sq_dist = (knn_points - q_points[:, None]).pow(2).sum(-1)  # (M, K)
    weights = valid / (sq_dist + eps)
    weights = weights / (weights.sum(1, keepdim=True) + eps)
    return (gather_padded(s_feats, indices) * weights[..., None]).sum(1)
