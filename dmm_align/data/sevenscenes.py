"""7-Scenes layout: ``<root>/<scene>/seq-XX/frame-NNNNNN.{color.png|color.jpg,depth.png,pose.txt}``.

Also reads a flat folder of frames (the layout of 3DMatch-format copies such as the shared redkitchen
sample), which becomes a single sequence. The synthetic benchmark writes this same layout.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dmm_align.data.errors import DataError
from dmm_align.data.frames import Frame, read_intrinsics, read_pose

__all__ = ["Sequence", "find_sequences", "list_frames", "find_intrinsics", "BadFrameLog"]

_FRAME = re.compile(r"^frame-(\d+)\.pose\.txt$")
_COLOR_SUFFIXES = (".color.png", ".color.jpg")


@dataclass(frozen=True)
class Sequence:
    """A folder of consecutive frames.

    Attributes:
        scene: scene name (e.g. ``redkitchen``).
        name: sequence name within the scene (e.g. ``seq-01``), ``""`` for a flat folder.
        path: the folder holding the frames.
    """

    scene: str
    name: str
    path: Path

    @property
    def key(self) -> str:
        return f"{self.scene}/{self.name}" if self.name else self.scene


class BadFrameLog:
    """Counts frames skipped under ``on_bad_frame=skip`` and why, and the fragments they dropped."""

    def __init__(self, policy: str = "error") -> None:
        if policy not in ("error", "skip"):
            raise DataError(None, f"data.on_bad_frame must be 'error' or 'skip', got {policy!r}")
        self.policy = policy
        self.skipped: list[DataError] = []
        self.dropped: list[str] = []

    def drop(self, message: str) -> None:
        """Records a fragment dropped because a frame of it was skipped (only under ``skip``)."""
        self.dropped.append(message)

    def handle(self, error: DataError) -> None:
        """Re-raises under ``error``; records the frame under ``skip``."""
        if self.policy == "error":
            raise error
        self.skipped.append(error)


def _scene_name(folder: Path) -> str:
    name = folder.name
    return name[len("7scenes-") :] if name.startswith("7scenes-") else name


def find_sequences(root: Path) -> list[Sequence]:
    """Sequences under ``root``: a flat folder of frames, or ``<scene>/<seq>/`` folders, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "dataset folder not found")
    if any(root.glob("frame-*.pose.txt")):
        return [Sequence(_scene_name(root), "", root)]
    sequences = [
        Sequence(seq_dir.parent.name, seq_dir.name, seq_dir)
        for seq_dir in sorted(root.glob("*/*"))
        if seq_dir.is_dir() and any(seq_dir.glob("frame-*.pose.txt"))
    ]
    if not sequences:
        raise DataError(root, "no frames found: expected frame-NNNNNN.pose.txt files here or in <scene>/<seq>/ folders")
    return sequences


def find_intrinsics(sequence: Sequence, default: np.ndarray | None) -> np.ndarray:
    """The first ``camera-intrinsics.txt`` in the sequence, scene or parent folder, else ``default``."""
    for folder in (sequence.path, sequence.path.parent, sequence.path.parent.parent):
        candidate = folder / "camera-intrinsics.txt"
        if candidate.is_file():
            return read_intrinsics(candidate)
    if default is None:
        raise DataError(sequence.path / "camera-intrinsics.txt", "no intrinsics file and no data.intrinsics in the config")
    return np.asarray(default, dtype=np.float64)


def list_frames(sequence: Sequence, pose_tolerance: float, bad_frames: BadFrameLog) -> list[Frame]:
    """All frames of a sequence with their validated poses, sorted by frame number."""
    frames = []
    for pose_file in sorted(sequence.path.glob("frame-*.pose.txt")):
        match = _FRAME.match(pose_file.name)
        if match is None:
            continue
        stem = pose_file.name[: -len(".pose.txt")]
        try:
            color_file = next(
                (sequence.path / (stem + s) for s in _COLOR_SUFFIXES if (sequence.path / (stem + s)).is_file()),
                None,
            )
            if color_file is None:
                raise DataError(sequence.path / (stem + ".color.png"), "colour image not found (.color.png or .color.jpg)")
            depth_file = sequence.path / (stem + ".depth.png")
            if not depth_file.is_file():
                raise DataError(depth_file, "depth image not found")
            frames.append(Frame(int(match.group(1)), color_file, depth_file, read_pose(pose_file, pose_tolerance)))
        except DataError as error:
            bad_frames.handle(error)
    return frames
