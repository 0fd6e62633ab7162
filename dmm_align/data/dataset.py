"""A torch Dataset over pair records and the collate function that builds :class:`PairBatch`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from dmm_align.data.errors import DataError
from dmm_align.data.frames import check_depth_matches, check_rigid, read_color, read_depth, read_gray
from dmm_align.data.index import PairRecord
from dmm_align.data.transforms import augment_cloud, cap_points, occlude_cloud
from dmm_align.models.features import PyramidRecipe
from dmm_align.types import PairBatch

__all__ = ["AugmentConfig", "PairSample", "PairDataset", "collate_pairs", "load_cloud", "network_image"]


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentation (the reference's defaults)."""

    enabled: bool = True
    max_angle: float = 0.18137993642342178  # 0.1 * pi / sqrt(3)
    translation_sigma: float = 0.05773502691896258  # 0.1 / sqrt(3)
    point_noise: float = 0.005


@dataclass(frozen=True)
class PairSample:
    """One loaded pair (see :class:`PairBatch` for the fields)."""

    image: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    image_scale: torch.Tensor
    points: torch.Tensor
    cloud_to_image: torch.Tensor
    scene: str
    pair_id: str
    overlap: float


def load_cloud(path: Path) -> np.ndarray:
    """Reads an (N, 3) .npy cloud, with a clear error for a missing or malformed file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "point cloud file not found")
    try:
        points = np.load(path)
    except (ValueError, OSError) as error:
        raise DataError(path, f"cannot read the point cloud: {error}") from None
    if points.ndim != 2 or points.shape[1] < 3 or len(points) == 0:
        raise DataError(path, f"expected a non-empty (N, 3) point array, got shape {points.shape}")
    points = points[:, :3].astype(np.float32)
    if not np.isfinite(points).all():
        raise DataError(path, "point cloud contains NaN or inf")
    return points


def network_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A decoded uint8 image as the networks take it: resized to ``size`` (h, w) by area averaging, scaled to
    [0, 1] and mean-subtracted per channel.

    Args:
        image: (H, W) grayscale or (H, W, 3) RGB uint8.
        size: (h, w) network input size.

    Returns:
        (C, h, w) float32.
    """
    height, width = size
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    image = image.astype(np.float32) / 255.0
    image = image - image.mean(axis=(0, 1), keepdims=True)
    return image[None] if image.ndim == 2 else image.transpose(2, 0, 1)


class FrameCache:
    """Decoded frames kept in memory up to a byte budget, so a frame seen again is not decoded again.

    Decoding a 640 x 480 PNG pair (image and depth) takes about 10 ms on one core, a training step's share
    that grows as the step gets faster; the training set of a benchmark is a few hundred frames. Frames are
    added until the budget is spent, then no more (no eviction: a cycling epoch would evict every frame
    before its next use). Each loader worker holds its own cache. A hit returns a copy, so a caller that
    writes into its sample cannot change the cached frame.

    Args:
        budget_mb: the cache's size in MiB (0: no cache).
    """

    def __init__(self, budget_mb: float) -> None:
        if budget_mb < 0:
            raise ValueError(f"frame_cache_mb must be >= 0, got {budget_mb}")
        self.budget = int(budget_mb * 2**20)
        self.used = 0
        self._frames: dict[tuple, np.ndarray] = {}

    def get(self, key: tuple, load: Callable[[], np.ndarray]) -> np.ndarray:
        """The frame under ``key``, from ``load()`` when not cached (then cached while the budget lasts)."""
        frame = self._frames.get(key)
        if frame is not None:
            return frame.copy()
        frame = load()
        if self.used + frame.nbytes <= self.budget:
            self._frames[key] = frame.copy()
            self.used += frame.nbytes
        return frame

    def __len__(self) -> int:
        return len(self._frames)


class PairDataset(Dataset):
    """Loads pairs for the network.

    Args:
        records: the pairs.
        image_size: (h, w) of the network input; the image is resized, the depth stays at full size.
        grayscale: 1-channel input (the reference) instead of RGB.
        point_cap: at most this many points per cloud (random subset), None for all.
        augment: training augmentation, None for none.
        occlusion_ratio: share of the cloud removed in local balls (0 = off).
        occlusion_ball_radius: radius of those balls, metres.
        pose_tolerance: rigidity tolerance of the ground truth.
        frame_cache_mb: decoded images and depths kept in memory, MiB (:class:`FrameCache`; 0: none).
        seed: base seed. Sample ``i`` draws its randomness (point cap, occlusion, augmentation) from
            ``(seed, i, 0)``; when augmenting, from ``(seed, i, 1 + epoch)``, so each epoch sees new
            augmentations and the same sample of the same epoch gets the same ones in every process, worker
            and resumed run. The epoch comes with the key (``dataset[(epoch, i)]``, as
            :class:`~dmm_align.data.samplers.EpochSampler` yields them) or, for ``dataset[i]``, from
            :attr:`epoch`.
    """

    def __init__(
        self,
        records: list[PairRecord],
        image_size: tuple[int, int],
        grayscale: bool = True,
        point_cap: int | None = None,
        augment: AugmentConfig | None = None,
        occlusion_ratio: float = 0.0,
        occlusion_ball_radius: float = 0.15,
        pose_tolerance: float = 1e-3,
        frame_cache_mb: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.records = records
        self.image_size = tuple(image_size)
        self.grayscale = grayscale
        self.point_cap = point_cap
        self.augment = augment if augment is not None and augment.enabled else None
        self.occlusion_ratio = occlusion_ratio
        self.occlusion_ball_radius = occlusion_ball_radius
        self.pose_tolerance = pose_tolerance
        self.frame_cache = FrameCache(frame_cache_mb)
        self._decoded_shapes: dict[Path, tuple[int, int]] = {}
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.records)

    def points_iter(self, limit: int | None = None) -> Iterator[np.ndarray]:
        """The (capped) clouds of the first ``limit`` pairs, without loading images (for calibration)."""
        for index, record in enumerate(self.records[:limit]):
            yield cap_points(load_cloud(record.cloud_file), self.point_cap, np.random.default_rng([self.seed, index]))

    def _image(self, record: PairRecord) -> tuple[np.ndarray, tuple[int, int]]:
        """The network image and the decoded image's (H, W)."""

        def load() -> np.ndarray:
            image = read_gray(record.image_file) if self.grayscale else read_color(record.image_file)
            self._decoded_shapes[record.image_file] = image.shape[:2]
            return network_image(image, self.image_size)

        network = self.frame_cache.get(("image", record.image_file, self.grayscale, self.image_size), load)
        return network, self._decoded_shapes[record.image_file]

    def _depth(self, record: PairRecord) -> np.ndarray:
        """(H, W) float32 depth in metres of the query frame."""
        key = ("depth", record.depth_file, record.depth_scale)
        return self.frame_cache.get(key, lambda: read_depth(record.depth_file, record.depth_scale))

    def sample_rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        """The generator of sample ``index``'s randomness in ``epoch`` (None: :attr:`epoch`)."""
        epoch = self.epoch if epoch is None else int(epoch)
        return np.random.default_rng([self.seed, index, 1 + epoch if self.augment else 0])

    def __getitem__(self, key: int | tuple[int, int]) -> PairSample:
        epoch, index = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (None, int(key))
        record = self.records[index]
        rng = self.sample_rng(index, epoch)
        image, original = self._image(record)
        depth = self._depth(record)
        check_depth_matches(depth, record.depth_file, original, record.image_file)
        points = load_cloud(record.cloud_file)
        cloud_to_image = check_rigid(record.cloud_to_image, f"{record.pair_id} cloud_to_image", self.pose_tolerance)
        if self.occlusion_ratio > 0:
            points = occlude_cloud(points, self.occlusion_ratio, rng, self.occlusion_ball_radius)
        points = cap_points(points, self.point_cap, rng)
        if self.augment is not None:
            points, cloud_to_image = augment_cloud(
                points, cloud_to_image, rng, self.augment.max_angle, self.augment.translation_sigma, self.augment.point_noise
            )
        height, width = self.image_size
        scale = np.array([width / original[1], height / original[0]], dtype=np.float32)
        return PairSample(
            image=torch.from_numpy(np.ascontiguousarray(image)),
            depth=torch.from_numpy(depth),
            intrinsics=torch.from_numpy(record.intrinsics.astype(np.float32)),
            image_scale=torch.from_numpy(scale),
            points=torch.from_numpy(np.ascontiguousarray(points)),
            cloud_to_image=torch.from_numpy(cloud_to_image.astype(np.float32)),
            scene=record.scene_name,
            pair_id=record.pair_id,
            overlap=record.overlap,
        )


def collate_pairs(samples: list[PairSample]) -> PairBatch:
    """Stacks images and depths, packs clouds with per-sample lengths."""
    depth_shapes = {tuple(s.depth.shape) for s in samples}
    if len(depth_shapes) > 1:
        raise DataError(None, f"cannot batch query depths of different sizes {sorted(depth_shapes)}; use batch_size=1")
    return PairBatch(
        image=torch.stack([s.image for s in samples]),
        depth=torch.stack([s.depth for s in samples]),
        intrinsics=torch.stack([s.intrinsics for s in samples]),
        image_scale=torch.stack([s.image_scale for s in samples]),
        points=torch.cat([s.points for s in samples]),
        lengths=torch.tensor([len(s.points) for s in samples], dtype=torch.long),
        cloud_to_image=torch.stack([s.cloud_to_image for s in samples]),
        scene=[s.scene for s in samples],
        pair_id=[s.pair_id for s in samples],
        overlap=torch.tensor([s.overlap for s in samples], dtype=torch.float32),
    )


@dataclass(frozen=True)
class PairCollate:
    """:func:`collate_pairs`, then, with a ``pyramid`` recipe, the batch's point graph built here.

    In a data loader worker this takes the pyramid's radius searches out of the training step (they run
    while the step computes). The graph is a deterministic function of the batch's points, so a model fed it
    computes what it computes when it builds the graph itself.
    """

    pyramid: PyramidRecipe | None = None

    def __call__(self, samples: list[PairSample]) -> PairBatch:
        batch = collate_pairs(samples)
        if self.pyramid is None:
            return batch
        from dmm_align.models.point.ops import build_pyramid_from

        return replace(batch, pcd_pyramid=build_pyramid_from(self.pyramid, batch.points, batch.lengths))
