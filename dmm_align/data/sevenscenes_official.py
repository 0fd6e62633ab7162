"""Microsoft 7-Scenes with its official train / test sequences (the ``7scenes`` dataset option).

Layout under the raw root (scene folders may carry a ``7scenes-`` prefix)::

    chess/TrainSplit.txt            lines ``sequence1`` ... (optional: the official table is the fallback)
    chess/TestSplit.txt
    chess/seq-01/frame-000000.color.png   (or .color.jpg)
    chess/seq-01/frame-000000.depth.png   uint16 mm, 65535 (or 0) = invalid
    chess/seq-01/frame-000000.pose.txt    4x4 camera-to-world, metres

A flat folder of frames (like the shared redkitchen sample) carries no split information and becomes a
single ``test`` split.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from dmm_align.data.errors import DataError
from dmm_align.data.readers import SevenScenesReader
from dmm_align.data.sevenscenes import Sequence
from dmm_align.registry import AXES

__all__ = ["SEVEN_SCENES_INTRINSICS", "SEVEN_SCENES_SPLITS", "SevenScenesDataset", "read_split_file"]

SEVEN_SCENES_INTRINSICS = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
"""(3, 3) depth-camera matrix of 7-Scenes (640x480)."""

SEVEN_SCENES_SPLITS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "chess": ((1, 2, 4, 6), (3, 5)),
    "fire": ((1, 2), (3, 4)),
    "heads": ((2,), (1,)),
    "office": ((1, 3, 4, 5, 8, 10), (2, 6, 7, 9)),
    "pumpkin": ((2, 3, 6, 8), (1, 7)),
    "redkitchen": ((1, 2, 5, 7, 8, 11, 13), (3, 4, 6, 12, 14)),
    "stairs": ((2, 3, 5, 6), (1, 4)),
}
"""Scene -> (train, test) sequence numbers, as in the dataset's ``TrainSplit.txt`` / ``TestSplit.txt``."""

_SPLIT_LINE = re.compile(r"^(?:sequence|seq-?)(\d+)$", re.IGNORECASE)


def read_split_file(path: Path) -> list[int]:
    """Sequence numbers listed in a 7-Scenes ``TrainSplit.txt`` / ``TestSplit.txt`` (``sequence1`` lines)."""
    numbers = []
    for line_number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        match = _SPLIT_LINE.match(text)
        if match is None:
            raise DataError(path, f"line {line_number}: expected 'sequenceN', got {text!r}")
        numbers.append(int(match.group(1)))
    return numbers


def _scene_key(folder_name: str) -> str:
    return folder_name[len("7scenes-") :] if folder_name.startswith("7scenes-") else folder_name


@AXES["dataset"].register("7scenes")
class SevenScenesDataset(SevenScenesReader):
    """7-Scenes with the official splits.

    Default splits, per scene present: train / test from the scene's ``TrainSplit.txt`` /
    ``TestSplit.txt`` when present, else from :data:`SEVEN_SCENES_SPLITS`; only sequences on disk are
    used. **val** = the last (highest-numbered) train sequence of every scene with at least two train
    sequences (so heads has none); it is removed from train. A scene neither file nor table knows goes to
    test whole. A flat folder gives ``None``: everything is test.

    Args:
        intrinsics: (3, 3) camera matrix used where no ``camera-intrinsics.txt`` is found; default
            fx=fy=585, cx=320, cy=240.
    """

    default_min_overlap: float | None = 0.5

    def __init__(self, intrinsics: list[list[float]] | None = None) -> None:
        super().__init__(SEVEN_SCENES_INTRINSICS.tolist() if intrinsics is None else intrinsics)

    def default_splits(self, root: Path) -> dict[str, list[str]] | None:
        sequences = self.find_sequences(root)
        if any(not sequence.name for sequence in sequences):
            return None
        by_scene: dict[Path, list[Sequence]] = {}
        for sequence in sequences:
            by_scene.setdefault(sequence.path.parent, []).append(sequence)
        splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
        for scene_dir, scene_sequences in by_scene.items():
            present = {}
            for sequence in scene_sequences:
                match = re.fullmatch(r"seq-?(\d+)", sequence.name)
                if match:
                    present[int(match.group(1))] = sequence.key
            table = SEVEN_SCENES_SPLITS.get(_scene_key(scene_dir.name))
            chosen = {}
            for split, file_name, column in (("train", "TrainSplit.txt", 0), ("test", "TestSplit.txt", 1)):
                if (scene_dir / file_name).is_file():
                    chosen[split] = read_split_file(scene_dir / file_name)
                elif table is not None:
                    chosen[split] = list(table[column])
            if not chosen:
                splits["test"].extend(sequence.key for sequence in scene_sequences)
                continue
            train = [present[n] for n in sorted(set(chosen.get("train", []))) if n in present]
            if len(train) >= 2:
                splits["val"].append(train.pop())
            splits["train"].extend(train)
            splits["test"].extend(present[n] for n in sorted(set(chosen.get("test", []))) if n in present)
        return {split: keys for split, keys in splits.items() if keys}
