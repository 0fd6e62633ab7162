"""RGB-D Scenes Dataset v2 (Lai et al.): ``imgs/scene_XX/NNNNN-{color,depth}.png`` plus ``pc/XX.pose``.

Layout under the raw root::

    imgs/scene_01/00000-color.png   640x480 RGB
    imgs/scene_01/00000-depth.png   640x480 uint16, millimetres, 0 = invalid
    pc/01.pose                      one line per frame, in frame order: ``qw qx qy qz tx ty tz``
                                    (unit quaternion + translation, camera-to-world, metres)
    pc/01.ply                       the reconstructed scene cloud (not used for pairs; see
                                    :meth:`RGBDScenesV2Reader.scene_cloud`)

Each ``imgs/scene_XX`` folder is one sequence whose scene name is ``scene_XX``. Pairs are built from
depth fragments exactly as for 7-Scenes (:mod:`dmm_align.data.pairs`); this dataset has no overlap
filter (``pairs.min_overlap: null``, as in 2D3D-MATR).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from dmm_align.data.errors import DataError
from dmm_align.data.frames import Frame
from dmm_align.data.readers import FrameReader
from dmm_align.data.sevenscenes import BadFrameLog, Sequence
from dmm_align.registry import AXES

__all__ = [
    "RGBDV2_INTRINSICS",
    "RGBDV2_SPLITS",
    "RGBDScenesV2Reader",
    "quaternion_pose",
    "read_pose_lines",
]

RGBDV2_INTRINSICS = np.array([[570.3, 0.0, 320.0], [0.0, 570.3, 240.0], [0.0, 0.0, 1.0]])
"""(3, 3) camera matrix of RGB-D Scenes v2 (640x480)."""

RGBDV2_SPLITS: dict[str, tuple[int, ...]] = {
    "train": tuple(range(1, 9)),
    "val": (9, 10),
    "test": (11, 12, 13, 14),
}
"""Scene numbers per split: train 1-8, val 9-10, test 11-14 (2D3D-MATR's test scenes)."""

_SCENE = re.compile(r"^scene_(\d+)$")
_FRAME_FILE = re.compile(r"^(\d+)-(color|depth)\.png$")


def quaternion_pose(values: np.ndarray) -> np.ndarray:
    """A (4, 4) transform from ``qw qx qy qz tx ty tz`` (the quaternion is normalised first).

    Args:
        values: (7,) quaternion (w, x, y, z) then translation.

    Returns:
        (4, 4) float64 rigid transform.

    Example:
        >>> quaternion_pose(np.array([1.0, 0, 0, 0, 1, 2, 3]))[:3, 3].tolist()
        [1.0, 2.0, 3.0]
    """
    w, x, y, z = np.asarray(values[:4], dtype=np.float64) / np.linalg.norm(values[:4])
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    pose[:3, 3] = values[4:7]
    return pose


def read_pose_lines(path: Path, tolerance: float) -> list[np.ndarray | DataError]:
    """Reads a ``.pose`` file: one ``qw qx qy qz tx ty tz`` line per frame.

    Args:
        path: the pose file.
        tolerance: largest accepted ``| |q| - 1 |``.

    Returns:
        Per line, the (4, 4) camera-to-world pose, or the :class:`DataError` (naming the file and line
        number) that makes the line unusable: wrong field count, a non-number, NaN / inf, a quaternion
        that is not unit within ``tolerance``. Trailing blank lines are ignored.

    Raises:
        DataError: the file is missing or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "pose file not found (expected pc/XX.pose for imgs/scene_XX)")
    try:
        lines = path.read_text().rstrip().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(path, f"cannot read the pose file: {error}") from None
    poses: list[np.ndarray | DataError] = []
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if len(fields) != 7:
            problem = f"line {number}: expected 7 fields (qw qx qy qz tx ty tz), got {len(fields)}"
            poses.append(DataError(path, problem))
            continue
        try:
            values = np.array([float(field) for field in fields])
        except ValueError:
            poses.append(DataError(path, f"line {number}: not a number in {line.strip()!r}"))
            continue
        if not np.isfinite(values).all():
            poses.append(DataError(path, f"line {number}: pose contains NaN or inf"))
            continue
        norm = float(np.linalg.norm(values[:4]))
        if abs(norm - 1.0) > tolerance:
            problem = f"line {number}: quaternion norm is {norm:.6f}, not 1 (tolerance {tolerance:g}, data.pose_tolerance)"
            poses.append(DataError(path, problem))
            continue
        poses.append(quaternion_pose(values))
    return poses


@AXES["dataset"].register("rgbdv2")
class RGBDScenesV2Reader(FrameReader):
    """RGB-D Scenes v2: one sequence per ``imgs/scene_XX``, poses from ``pc/XX.pose``.

    Default splits (by scene number, only scenes present): train = scenes 01-08, val = 09-10,
    test = 11-14 (2D3D-MATR's test scenes); a scene outside 1-14 goes to test.

    Args:
        intrinsics: (3, 3) camera matrix; default fx=fy=570.3, cx=320, cy=240.
    """

    default_min_overlap: float | None = None

    def __init__(self, intrinsics: list[list[float]] | None = None) -> None:
        super().__init__(RGBDV2_INTRINSICS.tolist() if intrinsics is None else intrinsics)

    def find_sequences(self, root: Path) -> list[Sequence]:
        root = Path(root)
        if not root.is_dir():
            raise DataError(root, "dataset folder not found")
        sequences = [
            Sequence(folder.name, "", folder)
            for folder in sorted((root / "imgs").glob("scene_*"))
            if folder.is_dir() and _SCENE.match(folder.name)
        ]
        if not sequences:
            raise DataError(root / "imgs", "no scene folders found: expected imgs/scene_XX/ with NNNNN-color.png files")
        return sequences

    @staticmethod
    def pose_file(sequence: Sequence) -> Path:
        """``<root>/pc/XX.pose`` for ``<root>/imgs/scene_XX``."""
        return sequence.path.parent.parent / "pc" / f"{_SCENE.match(sequence.path.name).group(1)}.pose"

    def list_frames(self, sequence: Sequence, pose_tolerance: float, bad_frames: BadFrameLog) -> list[Frame]:
        """Frames ``00000 ..`` of the scene, line i of the pose file being frame i.

        A pose file whose line count differs from the number of frames is an error for the whole scene
        (under ``skip`` the scene is skipped); a bad line or a missing colour / depth file skips one frame.
        """
        pose_file = self.pose_file(sequence)
        numbers: dict[int, dict[str, Path]] = {}
        for path in sequence.path.iterdir():
            match = _FRAME_FILE.match(path.name)
            if match:
                numbers.setdefault(int(match.group(1)), {})[match.group(2)] = path
        try:
            poses = read_pose_lines(pose_file, pose_tolerance)
            if sorted(numbers) != list(range(len(poses))):
                found = f"{len(numbers)} frame(s)" + (f" numbered {min(numbers)}-{max(numbers)}" if numbers else "")
                raise DataError(
                    pose_file,
                    f"has {len(poses)} pose line(s) but {sequence.path} has {found}; "
                    "expected one line per frame, frames numbered from 00000 without gaps",
                )
        except DataError as error:
            bad_frames.handle(error)
            return []
        frames = []
        for number, pose in enumerate(poses):
            files = numbers[number]
            stem = sequence.path / f"{number:05d}"
            try:
                if isinstance(pose, DataError):
                    raise pose
                if "color" not in files:
                    raise DataError(Path(f"{stem}-color.png"), "colour image not found")
                if "depth" not in files:
                    raise DataError(Path(f"{stem}-depth.png"), "depth image not found")
                frames.append(Frame(number, files["color"], files["depth"], pose))
            except DataError as error:
                bad_frames.handle(error)
        return frames

    def intrinsics(self, sequence: Sequence) -> np.ndarray:
        return self.default_intrinsics

    def default_splits(self, root: Path) -> dict[str, list[str]] | None:
        splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
        for sequence in self.find_sequences(root):
            number = int(_SCENE.match(sequence.scene).group(1))
            split = next((name for name, scenes in RGBDV2_SPLITS.items() if number in scenes), "test")
            splits[split].append(sequence.key)
        return {split: keys for split, keys in splits.items() if keys}

    def scene_cloud(self, sequence: Sequence) -> np.ndarray:
        """The dataset's reconstructed scene cloud ``pc/XX.ply`` (world frame), for sanity checks.

        Returns:
            (N, 3) float32 points.
        """
        import open3d as o3d

        path = self.pose_file(sequence).with_suffix(".ply")
        if not path.is_file():
            raise DataError(path, "scene cloud not found")
        points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float32)
        if len(points) == 0:
            raise DataError(path, "scene cloud is empty or unreadable")
        return points
