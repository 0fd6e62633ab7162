"""Frame readers reject bad input with an error that names the file and the problem."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from dmm_align.data.errors import DataError
from dmm_align.data.frames import check_depth_matches, read_color, read_depth, read_intrinsics, read_pose


def _write_png(path: Path, image: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), image)
    return path


def test_depth_reader_marks_both_invalid_codes(tmp_path: Path) -> None:
    raw = np.array([[0, 1000], [65535, 2500]], dtype=np.uint16)
    depth = read_depth(_write_png(tmp_path / "d.depth.png", raw))
    np.testing.assert_allclose(depth, [[0.0, 1.0], [0.0, 2.5]])


def test_missing_image(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"missing\.color\.png: file not found"):
        read_color(tmp_path / "missing.color.png")


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_image(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"frame{suffix}"
    assert cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="truncated") as info:
        read_color(path)
    assert info.value.path == path


def test_garbage_image(tmp_path: Path) -> None:
    path = tmp_path / "frame.png"
    path.write_bytes(b"not an image at all" * 10 + b"IEND\xaeB`\x82")
    with pytest.raises(DataError, match="cannot be decoded"):
        read_color(path)


def test_depth_of_wrong_dtype(tmp_path: Path) -> None:
    path = _write_png(tmp_path / "d.png", np.zeros((4, 4, 3), dtype=np.uint8))
    with pytest.raises(DataError, match="uint16"):
        read_depth(path)


def test_depth_of_wrong_size() -> None:
    with pytest.raises(DataError, match=r"depth is 320x240 but its image c\.png is 640x480"):
        check_depth_matches(np.zeros((240, 320)), Path("d.png"), (480, 640), Path("c.png"))


def _pose(tmp_path: Path, matrix: np.ndarray) -> Path:
    path = tmp_path / "frame.pose.txt"
    np.savetxt(path, matrix)
    return path


def test_pose_accepts_real_orthonormality_error(tmp_path: Path) -> None:
    matrix = np.eye(4)
    matrix[:3, :3] += 1e-4
    read_pose(_pose(tmp_path, matrix), tolerance=1e-3)


def test_pose_with_nan(tmp_path: Path) -> None:
    matrix = np.eye(4)
    matrix[0, 3] = np.nan
    with pytest.raises(DataError, match="NaN"):
        read_pose(_pose(tmp_path, matrix))


def test_pose_not_rigid(tmp_path: Path) -> None:
    matrix = np.diag([1.0, 2.0, 1.0, 1.0])
    with pytest.raises(DataError, match="not rigid.*pose_tolerance"):
        read_pose(_pose(tmp_path, matrix), tolerance=1e-3)


def test_pose_wrong_shape(tmp_path: Path) -> None:
    path = tmp_path / "frame.pose.txt"
    path.write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(DataError, match="4x4"):
        read_pose(path)


def test_missing_intrinsics(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="intrinsics file not found"):
        read_intrinsics(tmp_path / "camera-intrinsics.txt")


def test_bad_intrinsics(tmp_path: Path) -> None:
    path = tmp_path / "camera-intrinsics.txt"
    path.write_text("0 0 320\n0 585 240\n0 0 1\n")
    with pytest.raises(DataError, match="positive focal"):
        read_intrinsics(path)
