"""Dataset readers: how one raw dataset lays out its sequences, frames, poses and intrinsics.

Each dataset is a :class:`FrameReader` subclass registered on the ``dataset`` axis; ``prepare`` and the
DataModule only talk to this interface, so the pair construction is written once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dmm_align.data.frames import Frame
from dmm_align.data.sevenscenes import BadFrameLog, Sequence, find_intrinsics, find_sequences, list_frames

__all__ = ["FrameReader", "SevenScenesReader"]


class FrameReader:
    """Reads the sequences of one raw dataset.

    Args:
        intrinsics: (3, 3) default camera matrix, used where the dataset ships none.
    """

    def __init__(self, intrinsics: list[list[float]] | None = None) -> None:
        self.default_intrinsics = None if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)

    def find_sequences(self, root: Path) -> list[Sequence]:
        raise NotImplementedError

    def list_frames(self, sequence: Sequence, pose_tolerance: float, bad_frames: BadFrameLog) -> list[Frame]:
        raise NotImplementedError

    def intrinsics(self, sequence: Sequence) -> np.ndarray:
        raise NotImplementedError

    def default_splits(self, root: Path) -> dict[str, list[str]] | None:
        """The split specification used when the config gives none (None: see ``resolve_splits``)."""
        return None


class SevenScenesReader(FrameReader):
    """7-Scenes layout (``<scene>/seq-XX/frame-*``) or a flat folder of frames."""

    def find_sequences(self, root: Path) -> list[Sequence]:
        return find_sequences(root)

    def list_frames(self, sequence: Sequence, pose_tolerance: float, bad_frames: BadFrameLog) -> list[Frame]:
        return list_frames(sequence, pose_tolerance, bad_frames)

    def intrinsics(self, sequence: Sequence) -> np.ndarray:
        return find_intrinsics(sequence, self.default_intrinsics)
