"""One LightningDataModule for every dataset: it resolves a prepared folder (preparing one on demand)
and serves train / val / test pairs."""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from dmm_align.data.dataset import AugmentConfig, PairCollate, PairDataset
from dmm_align.models.features import PyramidRecipe
from dmm_align.data.errors import DataError
from dmm_align.data.index import PairIndex, PairRecord
from dmm_align.data.pairs import PairParams
from dmm_align.data.prepare import prepare_pairs
from dmm_align.data.samplers import EpochSampler, ResumableDataLoader, ShardSampler
from dmm_align.data.readers import FrameReader
from dmm_align.paths import resolve_path

__all__ = ["PairDataModule"]

log = logging.getLogger(__name__)


class PairDataModule(L.LightningDataModule):
    """Serves pairs of one dataset.

    Folder keys, one meaning each: ``root`` is a folder written by ``prepare``; ``raw_root`` holds raw
    frames; with only ``raw_root`` (or a dataset default), the pairs are prepared into
    ``cache_dir/<name>-<hash of the prepare parameters>``. ``test_root`` names another prepared folder
    for testing; otherwise test = the index's ``test`` split, or ``val`` when it has none.

    Args:
        reader: the dataset's reader (the ``dataset`` axis).
        name: dataset name.
        root, raw_root, test_root, cache_dir: folders (relative ones resolve from the repository root).
        splits: split specification for ``prepare`` (None: the dataset's default).
        pairs: :class:`PairParams` fields.
        pose_tolerance: rigidity tolerance for poses.
        on_bad_frame: ``error`` or ``skip``.
        image_height, image_width: network input size.
        grayscale: 1-channel input.
        point_cap: points per cloud at most.
        batch_size, num_workers: loader settings (batch size per process).
        pyramid_in_loader: the loader builds each batch's point graph with the model's recipe (in its
            workers with ``num_workers`` > 0, beside the step; :class:`~dmm_align.data.dataset.PairCollate`)
            when the attached model has one (``pyramid_recipe()``); the model builds it otherwise.
        frame_cache_mb: decoded images and depths each split's dataset keeps in memory, MiB, per process
            (:class:`~dmm_align.data.dataset.FrameCache`; 0: none).
        augment: :class:`AugmentConfig` fields (training only).
        occlusion_ratio, occlusion_ball_radius: occlusion degradation of every split (0 = off).
        max_pairs: split -> cap on the number of pairs (evenly spaced subset), None for all.
        seed: base seed of the training order (a permutation per (seed, epoch)) and of the per-sample
            randomness (per (seed, epoch, index); see :class:`PairDataset`).
        progress: show progress bars while preparing.
    """

    def __init__(
        self,
        reader: FrameReader,
        name: str,
        root: str | None = None,
        raw_root: str | None = None,
        test_root: str | None = None,
        cache_dir: str = ".cache",
        splits: dict[str, list[str]] | None = None,
        pairs: dict[str, Any] | None = None,
        pose_tolerance: float = 1e-3,
        on_bad_frame: str = "error",
        image_height: int = 480,
        image_width: int = 640,
        grayscale: bool = True,
        point_cap: int | None = None,
        batch_size: int = 1,
        num_workers: int = 0,
        pyramid_in_loader: bool = False,
        frame_cache_mb: float = 0.0,
        augment: dict[str, Any] | None = None,
        occlusion_ratio: float = 0.0,
        occlusion_ball_radius: float = 0.15,
        max_pairs: dict[str, int | None] | None = None,
        seed: int = 0,
        progress: bool = True,
    ) -> None:
        super().__init__()
        self.reader = reader
        self.name = name
        self.root = resolve_path(root)
        self.raw_root = resolve_path(raw_root)
        self.test_root = resolve_path(test_root)
        self.cache_dir = resolve_path(cache_dir)
        self.splits = None if splits is None else {k: list(v) for k, v in dict(splits).items()}
        self.pair_params = PairParams(**dict(pairs or {}))
        self.pose_tolerance = pose_tolerance
        self.on_bad_frame = on_bad_frame
        self.image_size = (image_height, image_width)
        self.grayscale = grayscale
        self.point_cap = point_cap
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.pyramid_in_loader = pyramid_in_loader
        self.frame_cache_mb = frame_cache_mb
        self.augment = AugmentConfig(**dict(augment or {}))
        self.occlusion_ratio = occlusion_ratio
        self.occlusion_ball_radius = occlusion_ball_radius
        self.max_pairs = dict(max_pairs or {})
        self.seed = seed
        self.progress = progress
        self._index: PairIndex | None = None
        self._test_index: PairIndex | None = None

    # ------------------------------------------------------------------ folders
    def _prepared_root(self, raw_root: Path) -> Path:
        key_source = {
            "dataset": self.name,
            "raw_root": str(raw_root),
            "splits": self.splits,
            "pairs": asdict(self.pair_params),
            "pose_tolerance": self.pose_tolerance,
            "on_bad_frame": self.on_bad_frame,
        }
        key = hashlib.sha1(json.dumps(key_source, sort_keys=True).encode()).hexdigest()[:12]
        return self.cache_dir / f"{self.name}-{key}"

    def _raw_root(self) -> Path:
        if self.raw_root is not None:
            return self.raw_root
        default = getattr(self.reader, "default_raw_root", None)
        raw_root = default(self.cache_dir, self.progress) if default is not None else None
        if raw_root is None:
            raise DataError(None, f"data.root or data.raw_root must be set for dataset {self.name!r}")
        if not Path(raw_root).is_dir():
            raise DataError(raw_root, f"raw frames of dataset {self.name!r} not found; set data.raw_root or data.root")
        return Path(raw_root)

    def index(self) -> PairIndex:
        """The pair index, prepared on first use when only raw frames are given."""
        if self._index is None:
            if self.root is not None:
                self._index = PairIndex.read(self.root, self.raw_root)
            else:
                raw_root = self._raw_root()
                out = self._prepared_root(raw_root)
                if (out / "index.json").is_file():
                    self._index = PairIndex.read(out)
                else:
                    report = prepare_pairs(
                        self.name, self.reader, raw_root, out, self.pair_params, self.splits,
                        self.pose_tolerance, self.on_bad_frame, self.progress,
                    )
                    log.info("prepared %s: %s", self.name, report.summary())
                    self._index = report.index
        return self._index

    def records(self, split: str) -> list[PairRecord]:
        """Records of ``split`` (test falls back to val; ``max_pairs`` applied)."""
        if split == "test" and self.test_root is not None:
            if self._test_index is None:
                self._test_index = PairIndex.read(self.test_root)
            index = self._test_index
        else:
            index = self.index()
        name = "val" if split == "test" and "test" not in index.splits else split
        records = index.records(name)
        if not records:
            raise DataError(index.path, f"split {name!r} has no pairs")
        cap = self.max_pairs.get(split)
        if cap is not None and len(records) > cap:
            records = [records[i] for i in np.linspace(0, len(records) - 1, cap).round().astype(int)]
        return records

    # ------------------------------------------------------------------ loaders
    def skips(self, split: str = "test") -> dict[str, list[str]]:
        """What ``prepare`` skipped in the index that serves ``split``: bad frames and dropped fragments."""
        index = self._test_index if split == "test" and self.test_root is not None else self.index()
        if index is None:
            index = PairIndex.read(self.test_root)
        return {"skipped": list(index.skipped), "dropped": list(index.dropped)}

    def dataset(self, split: str) -> PairDataset:
        return PairDataset(
            self.records(split),
            self.image_size,
            grayscale=self.grayscale,
            point_cap=self.point_cap,
            augment=self.augment if split == "train" else None,
            occlusion_ratio=self.occlusion_ratio,
            occlusion_ball_radius=self.occlusion_ball_radius,
            pose_tolerance=self.pose_tolerance,
            frame_cache_mb=self.frame_cache_mb,
            seed=self.seed,
        )

    def _loader_options(self) -> dict[str, Any]:
        # a generator of its own: iterating a loader draws its worker base seed from it, not from the global
        # RNG that the model's training step reads
        return {
            "batch_size": self.batch_size,
            "num_workers": self.num_workers,
            "collate_fn": PairCollate(self._pyramid_recipe()),
            "persistent_workers": self.num_workers > 0,
            "generator": torch.Generator().manual_seed(self.seed % 2**63),
        }

    def _pyramid_recipe(self) -> PyramidRecipe | None:
        """The attached model's point-graph recipe when the loader builds the graph, else None (read when a
        loader is made: after the model calibrated its neighbour caps at the start of fitting)."""
        if not self.pyramid_in_loader or self.trainer is None:
            return None
        recipe = getattr(self.trainer.lightning_module, "pyramid_recipe", None)
        return recipe() if callable(recipe) else None

    def _training_progress(self) -> tuple[int, float]:
        """(batches of the current training epoch consumed, batches per epoch), from the attached trainer."""
        trainer = self.trainer
        if trainer is None:
            return 0, math.inf
        return trainer.fit_loop.epoch_loop.batch_progress.current.ready, trainer.num_training_batches

    def prepare_data(self) -> None:
        self.index()

    def train_dataloader(self) -> ResumableDataLoader:
        """Training order: a (seed, epoch) permutation, this process's share of it (under torch.distributed),
        resumable mid-epoch from a checkpoint (:mod:`dmm_align.data.samplers`)."""
        dataset = self.dataset("train")
        return ResumableDataLoader(
            dataset, sampler=EpochSampler(dataset, seed=self.seed), progress=self._training_progress,
            **self._loader_options(),
        )

    def _evaluation_loader(self, split: str) -> DataLoader:
        """The pairs in order; under torch.distributed each process a disjoint share, without padding."""
        dataset = self.dataset(split)
        return DataLoader(dataset, sampler=ShardSampler(dataset), **self._loader_options())

    def val_dataloader(self) -> DataLoader:
        return self._evaluation_loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._evaluation_loader("test")
