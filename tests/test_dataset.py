"""The DataModule on the synthetic benchmark: batching, resizing, point cap, augmentation consistency."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from dmm_align.config import compose
from dmm_align.data.dataset import FrameCache
from dmm_align.geometry import apply_transform, project, sample_depth


@pytest.fixture(scope="module")
def datamodule():
    cfg = compose("train", ["data.progress=false", "data.batch_size=2", "paths.run_dir=/tmp/unused"])
    return instantiate(cfg.data, _convert_="partial")


def _depth_agreement(points: torch.Tensor, cloud_to_image: torch.Tensor, intrinsics: torch.Tensor, depth: torch.Tensor) -> float:
    """Median |z - query depth| of the cloud points that land on valid query depth (metres)."""
    pixels, z = project(apply_transform(points, cloud_to_image), intrinsics)
    measured = sample_depth(depth, pixels)
    valid = (measured > 0) & (z > 0)
    return float((z[valid] - measured[valid]).abs().median())


def test_batches_pack_clouds_and_keep_original_resolution(datamodule) -> None:
    batch = next(iter(datamodule.val_dataloader()))
    assert batch.batch_size == 2
    assert batch.image.shape == (2, 1, 240, 320)
    assert batch.depth.shape == (2, 480, 640)
    assert torch.allclose(batch.image_scale, torch.tensor([[0.5, 0.5], [0.5, 0.5]]))
    assert int(batch.lengths.sum()) == batch.points.shape[0]
    assert all(len(batch.points_of(i)) == int(batch.lengths[i]) <= 8000 for i in range(2))
    assert batch.intrinsics[0, 0, 0] == 585.0  # intrinsics stay at the original resolution


def test_ground_truth_agrees_with_query_depth(datamodule) -> None:
    sample = datamodule.dataset("val")[0]
    assert _depth_agreement(sample.points, sample.cloud_to_image, sample.intrinsics, sample.depth) < 0.03


def test_augmentation_moves_the_cloud_and_keeps_the_pair_consistent(datamodule) -> None:
    train = datamodule.dataset("train")
    plain = datamodule.dataset("val")
    plain.records = train.records  # the same pairs without augmentation
    moved, original = train[0], plain[0]
    assert not torch.allclose(moved.cloud_to_image, original.cloud_to_image)
    assert _depth_agreement(moved.points, moved.cloud_to_image, moved.intrinsics, moved.depth) < 0.03


def test_evaluation_samples_are_deterministic(datamodule) -> None:
    first, second = datamodule.dataset("test")[3], datamodule.dataset("test")[3]
    assert torch.equal(first.points, second.points) and torch.equal(first.image, second.image)


def test_occlusion_option_removes_points(datamodule) -> None:
    datamodule.occlusion_ratio, datamodule.point_cap = 0.4, None
    try:
        sample = datamodule.dataset("test")[0]
    finally:
        datamodule.occlusion_ratio, datamodule.point_cap = 0.0, 8000
    full = np.load(datamodule.records("test")[0].cloud_file)
    assert 0.5 * len(full) <= len(sample.points) <= 0.6 * len(full)


def test_cached_frames_give_the_same_samples_and_stay_unchanged(datamodule) -> None:
    cached = datamodule.dataset("val")
    uncached = datamodule.dataset("val")
    uncached.frame_cache = FrameCache(0)
    first = cached[1]
    first.image.add_(1.0)  # a caller writing into its sample leaves the cached frame as it was
    first.depth.zero_()
    again, reference = cached[1], uncached[1]
    assert len(cached.frame_cache) == 2 and len(uncached.frame_cache) == 0
    for name in ("image", "depth", "points", "image_scale", "intrinsics", "cloud_to_image"):
        assert torch.equal(getattr(again, name), getattr(reference, name)), name


def test_frame_cache_stops_adding_at_its_budget() -> None:
    cache = FrameCache(budget_mb=2.5 / 1024)  # 2.5 KiB: two frames of 1 KiB fit, the third does not
    loads = []

    def loader(key: int):
        def load() -> np.ndarray:
            loads.append(key)
            return np.full(256, key, dtype=np.float32)  # 1 KiB
        return load

    for key in (0, 1, 2, 0, 1, 2):
        assert (cache.get((key,), loader(key)) == key).all()
    assert loads == [0, 1, 2, 2] and len(cache) == 2 and cache.used == 2048
    with pytest.raises(ValueError, match="frame_cache_mb"):
        FrameCache(-1)
