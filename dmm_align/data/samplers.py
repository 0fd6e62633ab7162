"""Samplers and the training loader that make data order reproducible, resumable and shardable.

- :class:`EpochSampler` (training): the order of epoch ``e`` is a permutation drawn from ``(seed, e)``
  alone; it yields ``(epoch, index)`` so the dataset seeds each sample's randomness (augmentation, point cap)
  by ``(seed, epoch, index)``. Under ``torch.distributed`` each rank takes a strided share of that
  permutation, padded by wrapping so every rank runs the same number of steps. It can start an epoch
  part-way (:meth:`EpochSampler.resume`).
- :class:`ShardSampler` (validation / test): each rank a disjoint strided share ``rank, rank + W, ...`` of
  the pairs in order, without padding, so per-pair metrics concatenated across ranks count every pair once.
- :class:`ResumableDataLoader`: the training loader; its ``state_dict`` (Lightning's stateful-loader
  interface, stored in the checkpoint's fit-loop state) records the epoch and the batches consumed in it,
  so a run resumed from a mid-epoch checkpoint skips the batches it has already trained on.

Both samplers subclass :class:`~torch.utils.data.distributed.DistributedSampler`, so Lightning keeps them
(it only injects its own padding sampler into loaders whose sampler is not one).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sized
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data.distributed import DistributedSampler

__all__ = ["world", "epoch_permutation", "EpochSampler", "ShardSampler", "ResumableDataLoader"]

log = logging.getLogger(__name__)


def world() -> tuple[int, int]:
    """(world size, rank) of the initialized default process group, else (1, 0)."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


def epoch_permutation(size: int, seed: int, epoch: int) -> np.ndarray:
    """The training order of ``epoch``: a permutation of ``range(size)`` that depends on (seed, epoch) only."""
    return np.random.default_rng([int(seed) % 2**32, int(epoch)]).permutation(size)


class _Sharded(DistributedSampler):
    """A DistributedSampler subclass that takes its world from the default group (or 1 process)."""

    def __init__(self, data: Sized, num_replicas: int | None, rank: int | None, shuffle: bool, seed: int) -> None:
        size, this = world()
        super().__init__(
            data,  # type: ignore[arg-type]  # only its length is read
            num_replicas=size if num_replicas is None else num_replicas,
            rank=this if rank is None else rank,
            shuffle=shuffle,
            seed=int(seed),
        )
        self.size = len(data)


class EpochSampler(_Sharded):
    """The training order: a (seed, epoch) permutation, this rank's share of it, resumable part-way.

    Args:
        data: the dataset (only its length is read).
        seed: the order's seed (the run's ``seed``).
        num_replicas, rank: the process share (default: the initialized process group, else 1 / 0).

    Yields:
        ``(epoch, index)`` pairs (:class:`~dmm_align.data.dataset.PairDataset` accepts them as keys).
    """

    def __init__(self, data: Sized, seed: int = 0, num_replicas: int | None = None, rank: int | None = None) -> None:
        super().__init__(data, num_replicas, rank, shuffle=True, seed=seed)
        self._resume: tuple[int, int] | None = None

    def share(self, epoch: int) -> np.ndarray:
        """This rank's indices of ``epoch`` in order (the permutation padded by wrapping to a multiple of W)."""
        order = epoch_permutation(self.size, self.seed, epoch)
        total = math.ceil(self.size / self.num_replicas) * self.num_replicas
        if total > self.size:
            order = np.concatenate([order, np.resize(order, total - self.size)])
        return order[self.rank : total : self.num_replicas]

    def __len__(self) -> int:
        return math.ceil(self.size / self.num_replicas) if self.size else 0

    def resume(self, epoch: int, position: int) -> None:
        """The next iteration runs ``epoch`` from its ``position``-th index (a resumed mid-epoch run)."""
        self.epoch = int(epoch)
        self._resume = (int(epoch), int(position))

    def set_epoch(self, epoch: int) -> None:
        if self._resume is not None and self._resume[0] != epoch:
            self._resume = None  # a position of another epoch is stale
        self.epoch = int(epoch)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, start = self.epoch, 0
        if self._resume is not None and self._resume[0] == epoch:
            start = self._resume[1]
        self._resume = None
        for index in self.share(epoch)[start:]:
            yield epoch, int(index)


class ShardSampler(_Sharded):
    """Evaluation order: the pairs in order, this rank's strided share ``rank, rank + W, ...``, no padding.

    Args:
        data: the dataset (only its length is read).
        num_replicas, rank: the process share (default: the initialized process group, else 1 / 0).
    """

    def __init__(self, data: Sized, num_replicas: int | None = None, rank: int | None = None) -> None:
        super().__init__(data, num_replicas, rank, shuffle=False, seed=0)

    def __len__(self) -> int:
        return len(range(self.rank, self.size, self.num_replicas))

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.size, self.num_replicas))


class ResumableDataLoader(DataLoader):
    """A training loader over an :class:`EpochSampler` whose position is part of a checkpoint.

    Lightning stores ``state_dict()`` in the fit loop's checkpoint state and calls ``load_state_dict`` before
    it iterates the loader of a resumed run.

    Args:
        progress: returns (batches of the current epoch already consumed by training, batches per epoch);
            the DataModule passes the trainer's counters (the loader itself runs ahead of training by the
            prefetched batches, so its own count would be off). None: the state is the start of the sampler's
            current epoch.
        *args, **kwargs: :class:`~torch.utils.data.DataLoader` arguments; ``sampler`` must be an EpochSampler.
    """

    def __init__(self, *args: Any, progress: Callable[[], tuple[int, float]] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not isinstance(self.sampler, EpochSampler):
            raise TypeError(f"ResumableDataLoader needs an EpochSampler, got {type(self.sampler).__name__}")
        self._progress = progress

    def state_dict(self) -> dict[str, int]:
        sampler: EpochSampler = self.sampler  # type: ignore[assignment]
        consumed, per_epoch = self._progress() if self._progress is not None else (0, math.inf)
        epoch = int(sampler.epoch)
        if consumed >= min(per_epoch, len(self)):
            epoch, consumed = epoch + 1, 0  # saved at the end of an epoch: the next one starts from its beginning
        return {
            "epoch": epoch,
            "samples": int(consumed) * int(self.batch_size or 1),
            "num_replicas": int(sampler.num_replicas),
            "seed": int(sampler.seed),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sampler: EpochSampler = self.sampler  # type: ignore[assignment]
        samples = int(state["samples"])
        if int(state.get("seed", sampler.seed)) != sampler.seed:
            log.warning("resuming with seed %d over a checkpoint of seed %s: the data order changes",
                        sampler.seed, state.get("seed"))
        replicas = int(state.get("num_replicas", sampler.num_replicas))
        if replicas != sampler.num_replicas:
            log.warning("resuming on %d processes from a checkpoint of %d: the epoch's position is approximate",
                        sampler.num_replicas, replicas)
            samples = samples * replicas // sampler.num_replicas
        sampler.resume(int(state["epoch"]), samples)
