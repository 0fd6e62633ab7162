"""Packed point ops (grid subsampling, radius search, calibration), KPConv and the KPConv-FPN encoder."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from torch import nn

from dmm_align.models.features import PointFeatures, PointPyramid
from dmm_align.models.point import (
    KPConv,
    KPConvFPN,
    PackedGroupNorm,
    build_point_pyramid,
    calibrate_neighbors,
    grid_subsample,
    kernel_points,
    radius_neighbors,
)
from dmm_align.models.point.ops import gather_rows, neighbor_upper_bound
from dmm_align.registry import AXES

BACKENDS = ["grid", "open3d"]
CPU_SCALE = {"init_dim": 16, "fine_dim": 64}


def room_cloud(num_points: int, seed: int, size: float = 1.5) -> torch.Tensor:
    """(N, 3) noisy samples of a floor, two walls and a table top: a scan-like surface cloud."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(num_points, 2, generator=g) * size
    plane = torch.randint(0, 4, (num_points,), generator=g)
    zero = torch.zeros(num_points)
    candidates = torch.stack(
        [
            torch.stack([u[:, 0], u[:, 1], zero], 1),
            torch.stack([u[:, 0], zero, u[:, 1]], 1),
            torch.stack([zero, u[:, 0], u[:, 1]], 1),
            torch.stack([0.5 * u[:, 0], 0.5 * u[:, 1], zero + 0.4 * size], 1),
        ]
    )  # (4, N, 3)
    points = candidates[plane, torch.arange(num_points)]
    return points + 0.003 * torch.randn(num_points, 3, generator=g)


def packed(clouds: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.cat(clouds), torch.tensor([c.shape[0] for c in clouds])


# ---------------------------------------------------------------------------------------------- grid


def brute_grid_subsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Barycentres of the occupied voxels of one cloud, in lexicographic voxel order."""
    coords = np.floor(points / np.float32(voxel_size)).astype(np.int64)
    cells: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for coord, point in zip(map(tuple, coords), points.astype(np.float64), strict=True):
        cells.setdefault(coord, []).append(point)
    return np.array([np.mean(cells[key], axis=0) for key in sorted(cells)]).reshape(-1, 3)


def test_grid_subsample_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    clouds = [torch.rand(400, 3, generator=g) - 0.3, torch.rand(0, 3), torch.rand(150, 3, generator=g) * 0.5]
    points, lengths = packed(clouds)
    sub, sub_lengths = grid_subsample(points, lengths, 0.1)
    offsets = np.concatenate([[0], np.cumsum(sub_lengths.numpy())])
    assert sub.dtype == points.dtype
    for b, cloud in enumerate(clouds):
        expected = brute_grid_subsample(cloud.numpy(), 0.1)
        assert sub_lengths[b] == expected.shape[0]
        np.testing.assert_allclose(sub[offsets[b] : offsets[b + 1]].numpy(), expected, atol=1e-6)
    again, again_lengths = grid_subsample(points, lengths, 0.1)
    assert torch.equal(again, sub) and torch.equal(again_lengths, sub_lengths)


def test_grid_subsample_keeps_a_point_per_voxel() -> None:
    points = torch.tensor([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.5, 0.5, 0.5]])
    sub, lengths = grid_subsample(points, torch.tensor([3]), 0.1)
    assert lengths.tolist() == [2]
    torch.testing.assert_close(sub[0], points[:2].mean(0))
    torch.testing.assert_close(sub[1], points[2])


# ------------------------------------------------------------------------------------ radius search


def brute_radius_neighbors(
    query: np.ndarray,
    q_lengths: np.ndarray,
    support: np.ndarray,
    s_lengths: np.ndarray,
    radius: float,
    k: int,
) -> np.ndarray:
    out = np.full((query.shape[0], k), support.shape[0], dtype=np.int64)
    q_off = np.concatenate([[0], np.cumsum(q_lengths)])
    s_off = np.concatenate([[0], np.cumsum(s_lengths)])
    for b in range(len(q_lengths)):
        q = query[q_off[b] : q_off[b + 1]].astype(np.float64)
        s = support[s_off[b] : s_off[b + 1]].astype(np.float64)
        dist = np.linalg.norm(q[:, None] - s[None], axis=-1)
        for i in range(q.shape[0]):
            order = np.argsort(dist[i], kind="stable")
            order = order[dist[i, order] < radius][:k]
            out[q_off[b] + i, : order.shape[0]] = order + s_off[b]
    return out


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [1, 6, 64])
def test_radius_neighbors_matches_brute_force(backend: str, k: int) -> None:
    g = torch.Generator().manual_seed(1)
    # all samples occupy the same region, so a search crossing samples would be caught
    supports = [torch.rand(n, 3, generator=g) for n in (300, 0, 120, 200)]
    queries = [torch.rand(n, 3, generator=g) for n in (80, 10, 0, 50)]
    support, s_lengths = packed(supports)
    query, q_lengths = packed(queries)
    result = radius_neighbors(query, q_lengths, support, s_lengths, 0.2, k, backend=backend)
    expected = brute_radius_neighbors(
        query.numpy(), q_lengths.numpy(), support.numpy(), s_lengths.numpy(), 0.2, k
    )
    assert result.dtype == torch.long and result.shape == (query.shape[0], k)
    np.testing.assert_array_equal(result.numpy(), expected)
    if k == 64:
        assert (result == support.shape[0]).any()  # padding index = N


def test_radius_neighbors_backends_agree_on_a_scan() -> None:
    points, lengths = packed([room_cloud(3000, 0), room_cloud(2000, 1)])
    grid = radius_neighbors(points, lengths, points, lengths, 0.0625, 32, backend="grid")
    o3d = radius_neighbors(points, lengths, points, lengths, 0.0625, 32, backend="open3d")
    assert torch.equal(grid, o3d)
    assert (grid[:, 0] == torch.arange(points.shape[0])).all()  # a point is its own nearest neighbour


@pytest.mark.parametrize("radius, everyone_found", [(0.1, False), (4.0, True)])
def test_the_nearest_point_within_a_radius_is_the_same_from_every_backend(radius: float, everyone_found: bool) -> None:
    """A cap of one (the patches' nearest node, the decoder's upsampling) takes open3d's kd-tree search."""
    points, lengths = packed([room_cloud(3000, 0), room_cloud(2000, 1)])
    nodes, node_lengths = grid_subsample(points, lengths, 0.4)
    grid = radius_neighbors(points, lengths, nodes, node_lengths, radius, 1, backend="grid")
    o3d = radius_neighbors(points, lengths, nodes, node_lengths, radius, 1, backend="open3d")
    assert torch.equal(grid, o3d)
    found = grid[:, 0] < nodes.shape[0]
    assert found.any() and bool(found.all()) == everyone_found


def test_radius_neighbors_rejects_bad_arguments() -> None:
    points, lengths = torch.rand(10, 3), torch.tensor([10])
    with pytest.raises(ValueError):
        radius_neighbors(points, lengths, points, torch.tensor([5, 5]), 0.1, 4)
    with pytest.raises(ValueError, match="backend"):
        radius_neighbors(points, lengths, points, lengths, 0.1, 4, "kd")  # type: ignore[arg-type]


# -------------------------------------------------------------------------------------- calibration


def test_calibrate_neighbors_caps() -> None:
    clouds = [room_cloud(3000, seed) for seed in range(3)]
    limits = calibrate_neighbors(clouds, 3, voxel_size=0.025, radius_factor=2.5, sample_threshold=10**9)
    assert len(limits) == 3 and all(1 <= limit <= neighbor_upper_bound(2.5) for limit in limits)

    # level 0 is the raw clouds: the cap is the 80th percentile of the exact neighbour counts
    counts = []
    for cloud in clouds:
        dist = torch.cdist(cloud.double(), cloud.double())
        counts.append((dist < 0.0625).sum(1).clamp_max(neighbor_upper_bound(2.5)))
    counts = torch.cat(counts).sort().values
    assert limits[0] == int(counts[int(np.ceil(0.8 * counts.numel())) - 1])

    full = calibrate_neighbors(clouds, 3, 0.025, 2.5, keep_ratio=1.0, sample_threshold=10**9)
    assert full[0] == int(counts[-1]) and all(f >= l for f, l in zip(full, limits, strict=True))
    # stops early once every level has enough points, and accepts numpy arrays
    early = calibrate_neighbors((c.numpy() for c in clouds), 3, 0.025, 2.5, sample_threshold=10)
    assert len(early) == 3


# --------------------------------------------------------------------------------------------- KPConv


def test_kernel_points_deterministic_and_inside_radius() -> None:
    first, second = kernel_points(15, 0.0625), kernel_points(15, 0.0625)
    assert first.shape == (15, 3) and torch.equal(first, second)
    norms = first.norm(dim=1)
    assert norms[0] == 0 and (norms <= 0.0625).all()
    assert abs(norms[1:].mean().item() - 0.66 * 0.0625) < 1e-6
    pairwise = torch.cdist(first, first) + torch.eye(15)
    assert pairwise.min() > 0.3 * 0.0625  # spread out, no collapsed kernel points
    torch.testing.assert_close(KPConv(4, 8, 15, 0.1, 0.08).kernel_points, kernel_points(15, 0.1))


def naive_kpconv(
    conv: KPConv, feats: torch.Tensor, q: torch.Tensor, s: torch.Tensor, nbr: torch.Tensor
) -> torch.Tensor:
    """Per-query, per-neighbour loop of the KPConv formula."""
    out = torch.zeros(q.shape[0], conv.out_channels, dtype=torch.float64)
    kernel, weights = conv.kernel_points.double(), conv.weights.detach().double()
    for i in range(q.shape[0]):
        real = [j for j in nbr[i].tolist() if j < s.shape[0]]
        for j in real:
            offset = (s[j] - q[i]).double()
            influence = torch.clamp(1 - (offset - kernel).norm(dim=1) / conv.sigma, min=0)  # (K,)
            out[i] += torch.einsum("k,c,kco->o", influence, feats[j].double(), weights)
        out[i] /= max(len(real), 1)
    return out


def test_kpconv_matches_naive_and_has_gradients() -> None:
    torch.manual_seed(0)
    s = torch.rand(60, 3) * 0.3
    q = s[:20]
    lengths = torch.tensor([60])
    nbr = radius_neighbors(q, torch.tensor([20]), s, lengths, 0.1, 12)
    conv = KPConv(5, 7, 15, radius=0.1, sigma=0.08, chunk_size=8)  # several chunks
    feats = torch.randn(60, 5, requires_grad=True)
    out = conv(feats, q, s, nbr)
    assert out.shape == (20, 7)
    expected = naive_kpconv(conv, feats.detach(), q, s, nbr)
    torch.testing.assert_close(out.double(), expected, atol=1e-5, rtol=1e-4)
    padded = torch.cat([nbr, torch.full((20, 5), 60)], dim=1)  # extra padding changes nothing
    torch.testing.assert_close(conv(feats, q, s, padded), out)
    out.square().sum().backward()
    assert conv.weights.grad is not None and conv.weights.grad.abs().sum() > 0
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_packed_group_norm_is_per_sample_group_norm() -> None:
    torch.manual_seed(0)
    norm = PackedGroupNorm(12, max_groups=4)
    nn.init.normal_(norm.weight)
    nn.init.normal_(norm.bias)
    reference = nn.GroupNorm(4, 12)
    reference.load_state_dict(norm.state_dict())
    x = torch.randn(50, 12) * 3 + 1
    out = norm(x, [30, 20])
    for start, stop in ((0, 30), (30, 50)):
        expected = reference(x[start:stop].t().unsqueeze(0)).squeeze(0).t()
        torch.testing.assert_close(out[start:stop], expected, atol=1e-5, rtol=1e-5)
    assert PackedGroupNorm(24, max_groups=32).num_groups == 24 and PackedGroupNorm(48, 32).num_groups == 24


# --------------------------------------------------------------------------------------- KPConv-FPN


def test_point_pyramid_structure() -> None:
    points, lengths = packed([room_cloud(2000, 0), room_cloud(1500, 1)])
    pyramid = build_point_pyramid(points, lengths, 4, 0.025, 2.5, [24, 20, 16, 12], upsample_neighbors=3)
    assert isinstance(pyramid, PointPyramid) and pyramid.num_levels == 4 and pyramid.batch_size == 2
    assert pyramid.voxel_sizes == pytest.approx((0.025, 0.05, 0.1, 0.2))
    assert pyramid.radii == pytest.approx((0.0625, 0.125, 0.25, 0.5))
    assert torch.equal(pyramid.points[0], points)  # level 0 is the input as given
    for level in range(4):
        count = pyramid.points[level].shape[0]
        assert int(pyramid.lengths[level].sum()) == count
        assert pyramid.neighbors[level].shape == (count, [24, 20, 16, 12][level])
        if level < 3:
            finer, coarser = count, pyramid.points[level + 1].shape[0]
            assert coarser < finer
            assert pyramid.subsampling[level].shape == (coarser, [24, 20, 16, 12][level])
            assert int(pyramid.subsampling[level].max()) <= finer
            assert pyramid.upsampling[level].shape == (finer, 3)
            assert (pyramid.upsampling[level][:, 0] < coarser).all()  # every point has a coarser parent
            assert (pyramid.subsampling[level][:, 0] < finer).all()  # every node pools something
    voxelized = build_point_pyramid(points, lengths, 2, 0.025, 2.5, [8, 8], voxelize_input=True)
    assert voxelized.points[0].shape[0] < points.shape[0]


def test_kpconv_fpn_forward_shapes_and_gradients() -> None:
    torch.manual_seed(0)
    clouds = [room_cloud(2000, 0), room_cloud(2000, 1)]
    points, lengths = packed(clouds)
    net = KPConvFPN(neighbor_limits=(24, 24, 24, 24), **CPU_SCALE)
    out = net(points, lengths)
    assert isinstance(out, PointFeatures)
    assert out.feats_f.shape == (4000, 64) and torch.equal(out.points_f, points)
    assert out.feats_c.shape == (out.points_c.shape[0], 16 * 2**4) and net.coarse_dim == 256
    assert out.lengths_c.shape == (2,) and int(out.lengths_c.sum()) == out.points_c.shape[0]
    assert torch.equal(out.lengths_f, lengths) and (out.level_c, out.level_f) == (3, 0)
    assert torch.isfinite(out.feats_c).all() and torch.isfinite(out.feats_f).all()
    (out.feats_f.square().mean() + out.feats_c.square().mean()).backward()
    first_conv = net.encoder[0][0].conv.weights
    assert first_conv.grad is not None and first_conv.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())


def test_kpconv_fpn_samples_are_independent_and_pyramid_reusable() -> None:
    torch.manual_seed(0)
    net = KPConvFPN(neighbor_limits=(24, 24, 24, 24), upsample_neighbors=3, **CPU_SCALE).eval()
    first, second = room_cloud(1500, 2), room_cloud(1800, 3)
    points, lengths = packed([first, second])
    with torch.no_grad():
        joint = net(points, lengths)
        alone = net(first, torch.tensor([first.shape[0]]))
        reused = net(points, lengths, pyramid=net.build_pyramid(points, lengths))
    torch.testing.assert_close(joint.feats_f[:1500], alone.feats_f, atol=1e-4, rtol=1e-4)
    num_c = int(alone.lengths_c[0])
    torch.testing.assert_close(joint.feats_c[:num_c], alone.feats_c, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(reused.feats_f, joint.feats_f)


def test_kpconv_fpn_module_tree_and_registry() -> None:
    cpu = dict(KPConvFPN(**CPU_SCALE).named_parameters())
    paper = dict(KPConvFPN().named_parameters())
    assert list(cpu) == list(paper)
    assert KPConvFPN().coarse_dim == 1024 and KPConvFPN().fine_dim == 128
    assert "neighbor_limits" in KPConvFPN().state_dict()
    assert AXES["point_backbone"].get("kpconv_fpn") is KPConvFPN
    with pytest.raises(ValueError, match="neighbor_limits"):
        KPConvFPN(num_stages=3, neighbor_limits=(8, 8, 8, 8))


def test_kpconv_fpn_on_100k_points_is_bounded() -> None:
    points = room_cloud(100_000, 7, size=3.0)
    lengths = torch.tensor([100_000])
    net = KPConvFPN(neighbor_limits=(32, 32, 32, 32), **CPU_SCALE).eval()
    start = time.perf_counter()
    with torch.no_grad():
        out = net(points, lengths)
    elapsed = time.perf_counter() - start
    assert out.feats_f.shape == (100_000, 64)
    assert all(n.shape[1] == 32 for n in out.pyramid.neighbors)  # the caps bound the memory
    assert torch.isfinite(out.feats_f).all()
    assert elapsed < 60.0


def test_gather_rows_is_advanced_indexing_with_the_same_gradient() -> None:
    torch.manual_seed(0)
    feats = torch.randn(50, 6, requires_grad=True)
    indices = torch.randint(0, 50, (30, 7))  # repeated rows: their gradients add up
    weights = torch.randn(30, 7, 6)
    gathered = gather_rows(feats, indices)
    assert torch.equal(gathered, feats[indices])
    (grad_select,) = torch.autograd.grad((gathered * weights).sum(), feats)
    (grad_index,) = torch.autograd.grad((feats[indices] * weights).sum(), feats)
    torch.testing.assert_close(grad_select, grad_index, rtol=1e-5, atol=1e-6)
    assert gather_rows(feats, torch.zeros(0, 3, dtype=torch.long)).shape == (0, 3, 6)
