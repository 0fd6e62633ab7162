"""Dataset readers (RGB-D Scenes v2, 7-Scenes official splits, 2D3D-MATR metadata) and prepare's handling
of bad input, on tiny fixtures this file renders itself: a box room of planes seen by a moving camera."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dmm_align.data.errors import DataError
from dmm_align.data.index import PairIndex
from dmm_align.data.matr_pkl import index_from_matr_pkl, read_matr_pkl
from dmm_align.data.pairs import PairParams
from dmm_align.data.prepare import prepare_pairs
from dmm_align.data.readers import SevenScenesReader
from dmm_align.data.rgbdv2 import RGBDScenesV2Reader, quaternion_pose, read_pose_lines
from dmm_align.data.sevenscenes import BadFrameLog
from dmm_align.data.sevenscenes_official import SevenScenesDataset
from dmm_align.registry import AXES

K_SMALL = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
SIZE_SMALL = (120, 160)
# Walls of a box room, n . X = d in world coordinates (camera looks along +z, y points down).
PLANES = [((0, 0, 1), 3.0), ((0, 1, 0), 1.0), ((0, 1, 0), -1.2), ((1, 0, 0), -1.5), ((1, 0, 0), 2.5)]
PARAMS = PairParams(fragment_frames=2, query_window=4, query_stride=1, min_overlap=None)


# ---------------------------------------------------------------------------------------------- fixtures
def camera_pose(i: int) -> np.ndarray:
    """(4, 4) camera-to-world of frame i: a slow sideways move with a small pan and tilt."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("yx", [0.02 * i, 0.01 * i]).as_matrix()
    pose[:3, 3] = [0.03 * i, 0.01 * i, 0.02 * i]
    return pose


def render_depth(pose: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) metres: the nearest wall along each pixel ray."""
    rows, cols = np.mgrid[0 : size[0], 0 : size[1]]
    rays = np.stack([(cols - intrinsics[0, 2]) / intrinsics[0, 0], (rows - intrinsics[1, 2]) / intrinsics[1, 1],
                     np.ones(size)], axis=-1)
    directions = rays @ pose[:3, :3].T
    depth = np.full(size, np.inf)
    for normal, offset in PLANES:
        normal = np.asarray(normal, dtype=np.float64)
        denominator = directions @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (offset - normal @ pose[:3, 3]) / denominator
        depth = np.where((t > 0) & (t < depth), t, depth)
    return depth


def write_frame_images(color_file: Path, depth_file: Path, pose: np.ndarray, intrinsics: np.ndarray,
                       size: tuple[int, int]) -> None:
    depth = render_depth(pose, intrinsics, size)
    cv2.imwrite(str(depth_file), np.round(depth * 1000).astype(np.uint16))
    color = np.zeros((*size, 3), np.uint8)
    color[..., 0] = np.linspace(0, 255, size[1], dtype=np.uint8)[None]
    color[..., 1] = (depth * 60).clip(0, 255).astype(np.uint8)
    cv2.imwrite(str(color_file), color)


def write_sevenscenes_sequence(folder: Path, num_frames: int = 6, intrinsics: np.ndarray = K_SMALL,
                               size: tuple[int, int] = SIZE_SMALL) -> Path:
    """A folder of ``frame-NNNNNN.{color.png,depth.png,pose.txt}`` files."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(num_frames):
        stem = folder / f"frame-{i:06d}"
        write_frame_images(Path(f"{stem}.color.png"), Path(f"{stem}.depth.png"), camera_pose(i), intrinsics, size)
        np.savetxt(f"{stem}.pose.txt", camera_pose(i))
    return folder


def write_sevenscenes_flat(root: Path, num_frames: int = 6) -> Path:
    write_sevenscenes_sequence(root, num_frames)
    np.savetxt(root / "camera-intrinsics.txt", K_SMALL)
    return root


def write_sevenscenes_official(root: Path, num_frames: int = 6) -> Path:
    """``chess/seq-0{1,2,3}`` with TrainSplit.txt (1, 2) and TestSplit.txt (3), intrinsics at the root."""
    for seq in (1, 2, 3):
        write_sevenscenes_sequence(root / "chess" / f"seq-{seq:02d}", num_frames)
    (root / "chess" / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    (root / "chess" / "TestSplit.txt").write_text("sequence3\n")
    np.savetxt(root / "camera-intrinsics.txt", K_SMALL)
    return root


def pose_line(pose: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    return " ".join(f"{v:.9f}" for v in (w, x, y, z, *pose[:3, 3]))


def write_rgbdv2(root: Path, scenes: tuple[int, ...] = (1,), num_frames: int = 6, intrinsics: np.ndarray = K_SMALL,
                 size: tuple[int, int] = SIZE_SMALL, images: bool = True) -> Path:
    """``imgs/scene_XX/NNNNN-{color,depth}.png`` and ``pc/XX.pose``."""
    (root / "pc").mkdir(parents=True, exist_ok=True)
    for scene in scenes:
        folder = root / "imgs" / f"scene_{scene:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        for i in range(num_frames):
            if images:
                write_frame_images(folder / f"{i:05d}-color.png", folder / f"{i:05d}-depth.png", camera_pose(i),
                                   intrinsics, size)
            else:
                (folder / f"{i:05d}-color.png").touch()
                (folder / f"{i:05d}-depth.png").touch()
        (root / "pc" / f"{scene:02d}.pose").write_text("\n".join(pose_line(camera_pose(i)) for i in range(num_frames)) + "\n")
    return root


def replace_pose_line(root: Path, line: int, text: str) -> Path:
    pose_file = root / "pc" / "01.pose"
    lines = pose_file.read_text().splitlines()
    lines[line - 1] = text
    pose_file.write_text("\n".join(lines) + "\n")
    return pose_file


def projection_residual(cloud: np.ndarray, cloud_to_image: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray) -> float:
    """Median |z - depth| over the cloud points that land on a valid query pixel."""
    cam = cloud.astype(np.float64) @ cloud_to_image[:3, :3].T + cloud_to_image[:3, 3]
    z = cam[:, 2]
    front = z > 0.1
    u = np.round(intrinsics[0, 0] * cam[front, 0] / z[front] + intrinsics[0, 2]).astype(int)
    v = np.round(intrinsics[1, 1] * cam[front, 1] / z[front] + intrinsics[1, 2]).astype(int)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    observed = depth[v[inside], u[inside]]
    valid = observed > 0
    assert valid.sum() > 100, "too few cloud points land on the query"
    return float(np.median(np.abs(z[front][inside][valid] - observed[valid])))


def read_depth_m(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_ANYDEPTH).astype(np.float64) / 1000.0


# ---------------------------------------------------------------------------------------------- RGB-D v2
def test_rgbdv2_is_registered() -> None:
    assert AXES["dataset"].get("rgbdv2") is RGBDScenesV2Reader
    assert AXES["dataset"].get("7scenes") is SevenScenesDataset


def test_quaternion_pose_matches_scipy() -> None:
    rotation = Rotation.from_euler("zyx", [0.3, -0.2, 0.9])
    x, y, z, w = rotation.as_quat()
    pose = quaternion_pose(np.array([w, x, y, z, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(pose[:3, :3], rotation.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [1, 2, 3])


def test_rgbdv2_frames_and_poses(tmp_path: Path) -> None:
    root = write_rgbdv2(tmp_path, scenes=(1, 3), num_frames=4, images=False)
    reader = RGBDScenesV2Reader()
    sequences = reader.find_sequences(root)
    assert [s.key for s in sequences] == ["scene_01", "scene_03"]
    frames = reader.list_frames(sequences[1], 1e-3, BadFrameLog())
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert frames[2].color_file.name == "00002-color.png" and frames[2].depth_file.name == "00002-depth.png"
    for frame in frames:
        np.testing.assert_allclose(frame.pose, camera_pose(frame.index), atol=1e-8)
    np.testing.assert_allclose(reader.intrinsics(sequences[0]), [[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])


def test_rgbdv2_default_splits(tmp_path: Path) -> None:
    root = write_rgbdv2(tmp_path, scenes=tuple(range(1, 15)), num_frames=1, images=False)
    splits = RGBDScenesV2Reader().default_splits(root)
    assert splits == {
        "train": [f"scene_{i:02d}" for i in range(1, 9)],
        "val": ["scene_09", "scene_10"],
        "test": ["scene_11", "scene_12", "scene_13", "scene_14"],
    }
    partial = write_rgbdv2(tmp_path / "partial", scenes=(2, 12), num_frames=1, images=False)
    assert RGBDScenesV2Reader().default_splits(partial) == {"train": ["scene_02"], "test": ["scene_12"]}


@pytest.mark.parametrize(
    ("line", "problem"),
    [
        ("1 0 0 0 0.1 0.2", "line 3: expected 7 fields"),
        ("1 0 0 0 0.1 0.2 0.3 0.4", "line 3: expected 7 fields"),
        ("nan 0 0 0 0 0 0", "line 3: pose contains NaN"),
        ("1 0 0 0 0 inf 0", "line 3: pose contains NaN"),
        ("0.9 0.1 0 0 0 0 0", "line 3: quaternion norm"),
        ("1 0 0 0 zero 0 0", "line 3: not a number"),
    ],
)
def test_rgbdv2_bad_pose_line(tmp_path: Path, line: str, problem: str) -> None:
    root = write_rgbdv2(tmp_path, num_frames=4, images=False)
    pose_file = replace_pose_line(root, 3, line)
    reader = RGBDScenesV2Reader()
    sequence = reader.find_sequences(root)[0]
    with pytest.raises(DataError, match=problem) as caught:
        reader.list_frames(sequence, 1e-3, BadFrameLog("error"))
    assert caught.value.path == pose_file
    skipped = BadFrameLog("skip")
    assert [f.index for f in reader.list_frames(sequence, 1e-3, skipped)] == [0, 1, 3]
    assert len(skipped.skipped) == 1 and problem in str(skipped.skipped[0])


def test_rgbdv2_pose_count_must_match_frames(tmp_path: Path) -> None:
    root = write_rgbdv2(tmp_path, num_frames=4, images=False)
    pose_file = root / "pc" / "01.pose"
    pose_file.write_text(pose_file.read_text() + pose_line(camera_pose(9)) + "\n")
    reader = RGBDScenesV2Reader()
    sequence = reader.find_sequences(root)[0]
    with pytest.raises(DataError, match="has 5 pose line") as caught:
        reader.list_frames(sequence, 1e-3, BadFrameLog())
    assert caught.value.path == pose_file
    (root / "pc" / "01.pose").unlink()
    with pytest.raises(DataError, match="pose file not found"):
        reader.list_frames(sequence, 1e-3, BadFrameLog())


def test_rgbdv2_missing_colour_and_layout(tmp_path: Path) -> None:
    root = write_rgbdv2(tmp_path, num_frames=3, images=False)
    (root / "imgs" / "scene_01" / "00001-color.png").unlink()
    reader = RGBDScenesV2Reader()
    with pytest.raises(DataError, match="colour image not found") as caught:
        reader.list_frames(reader.find_sequences(root)[0], 1e-3, BadFrameLog())
    assert caught.value.path.name == "00001-color.png"
    with pytest.raises(DataError, match="imgs/scene_XX"):
        reader.find_sequences(tmp_path / "pc")


def test_rgbdv2_prepare_pairs_are_consistent(tmp_path: Path) -> None:
    root = write_rgbdv2(tmp_path / "raw", num_frames=6)
    report = prepare_pairs("rgbdv2", RGBDScenesV2Reader(K_SMALL.tolist()), root, tmp_path / "out", PARAMS,
                           {"test": ["scene_01"]}, progress=False)
    records = report.index.records("test")
    assert len(records) >= 4
    for record in records:
        cloud = np.load(record.cloud_file)
        first, query = record.fragment_frames[0], record.query_frame
        np.testing.assert_allclose(record.cloud_to_image, np.linalg.inv(camera_pose(query)) @ camera_pose(first), atol=1e-6)
        assert projection_residual(cloud, record.cloud_to_image, read_depth_m(record.depth_file), K_SMALL) < 0.01
    assert json.loads((tmp_path / "out" / "index.json").read_text())["params"]["pairs"]["min_overlap"] is None


def test_rgbdv2_scene_cloud(tmp_path: Path) -> None:
    import open3d as o3d

    root = write_rgbdv2(tmp_path, num_frames=1, images=False)
    points = np.random.default_rng(0).normal(size=(50, 3))
    o3d.io.write_point_cloud(str(root / "pc" / "01.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    reader = RGBDScenesV2Reader()
    np.testing.assert_allclose(reader.scene_cloud(reader.find_sequences(root)[0]), points, atol=1e-5)


# ---------------------------------------------------------------------------------------------- 7-Scenes
def test_sevenscenes_split_files(tmp_path: Path) -> None:
    root = write_sevenscenes_official(tmp_path, num_frames=1)
    splits = SevenScenesDataset().default_splits(root)
    # Train sequences 1, 2: the last one (seq-02) is val.
    assert splits == {"train": ["chess/seq-01"], "val": ["chess/seq-02"], "test": ["chess/seq-03"]}
    (root / "chess" / "TestSplit.txt").write_text("sequence3\nbogus\n")
    with pytest.raises(DataError, match="line 2"):
        SevenScenesDataset().default_splits(root)


def test_sevenscenes_official_table(tmp_path: Path) -> None:
    for scene, seqs in {"heads": (1, 2), "7scenes-office": range(1, 11), "mystery": (1,)}.items():
        for seq in seqs:
            folder = tmp_path / scene / f"seq-{seq:02d}"
            folder.mkdir(parents=True)
            np.savetxt(folder / "frame-000000.pose.txt", np.eye(4))
    splits = SevenScenesDataset().default_splits(tmp_path)
    office = "7scenes-office/seq-"
    assert splits["train"] == [*(f"{office}{n:02d}" for n in (1, 3, 4, 5, 8)), "heads/seq-02"]
    assert splits["val"] == [f"{office}10"]  # heads has one train sequence: no val
    assert splits["test"] == [*(f"{office}{n:02d}" for n in (2, 6, 7, 9)), "heads/seq-01", "mystery/seq-01"]


def test_sevenscenes_flat_folder_is_test_only(tmp_path: Path) -> None:
    root = write_sevenscenes_flat(tmp_path / "7scenes-kitchen", num_frames=4)
    reader = SevenScenesDataset()
    assert reader.default_splits(root) is None
    report = prepare_pairs("7scenes", reader, root, tmp_path / "out", PARAMS, progress=False)
    assert list(report.index.splits) == ["test"] and report.index.records("test")
    np.testing.assert_allclose(report.index.records("test")[0].intrinsics, K_SMALL)  # the file beats the default


def test_sevenscenes_prepare_official_layout(tmp_path: Path) -> None:
    root = write_sevenscenes_official(tmp_path / "raw", num_frames=4)
    report = prepare_pairs("7scenes", SevenScenesDataset(), root, tmp_path / "out", PARAMS, progress=False)
    assert set(report.index.splits) == {"train", "val", "test"}
    assert all(r.pair_id.startswith("chess/seq-03/") for r in report.index.records("test"))
    assert "pairs (train: " in report.summary()


# ---------------------------------------------------------------------------------------------- bad input
def _break_missing_colour(root: Path) -> Path:
    path = root / "frame-000002.color.png"
    path.unlink()
    return path


def _break_truncated_depth(root: Path) -> Path:
    path = root / "frame-000001.depth.png"
    path.write_bytes(path.read_bytes()[:200])
    return path


def _break_depth_size(root: Path) -> Path:
    path = root / "frame-000003.depth.png"
    cv2.imwrite(str(path), np.full((60, 80), 2000, np.uint16))
    return path


def _break_nan_pose(root: Path) -> Path:
    path = root / "frame-000004.pose.txt"
    pose = camera_pose(4)
    pose[0, 3] = np.nan
    np.savetxt(path, pose)
    return path


def _break_non_rigid_pose(root: Path) -> Path:
    path = root / "frame-000001.pose.txt"
    pose = camera_pose(1)
    pose[:3, :3] *= 1.1
    np.savetxt(path, pose)
    return path


BREAKERS = {
    "missing colour": (_break_missing_colour, "colour image not found"),
    "truncated PNG": (_break_truncated_depth, "truncated"),
    "depth size": (_break_depth_size, "depth is 80x60"),
    "NaN pose": (_break_nan_pose, "NaN"),
    "non-rigid pose": (_break_non_rigid_pose, "not rigid"),
}


@pytest.mark.parametrize("case", list(BREAKERS))
def test_bad_frame_is_an_error_or_a_counted_skip(tmp_path: Path, case: str) -> None:
    root = write_sevenscenes_flat(tmp_path / "raw")
    breaker, problem = BREAKERS[case]
    bad_file = breaker(root)
    out = tmp_path / "out"
    with pytest.raises(DataError, match=problem) as caught:
        prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, pose_tolerance=1e-3, progress=False)
    assert caught.value.path == bad_file
    assert not (out / "index.json").exists()
    report = prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, pose_tolerance=1e-3,
                           on_bad_frame="skip", progress=False)
    assert report.skipped and all(str(bad_file) in s for s in report.skipped)
    assert report.index.path.is_file() and "skipped" in report.summary()
    written = json.loads(report.index.path.read_text())
    assert written["skipped"] == report.skipped
    used = {str(r.image_file) for rs in report.index.splits.values() for r in rs}
    used |= {str(r.depth_file) for rs in report.index.splits.values() for r in rs}
    assert str(bad_file) not in used
    frame = bad_file.name[len("frame-") : len("frame-000000")]
    assert int(frame) not in {record.query_frame for record in report.index.records("test")}
    # the fragment holding the bad frame is dropped, and said so; no other fragment moves (frame numbers)
    assert not any(r.fragment_frames[0] <= int(frame) <= r.fragment_frames[1] for r in report.index.records("test"))
    assert any(f"frames {(int(frame) // PARAMS.stride) * PARAMS.stride}-" in message for message in report.dropped)
    assert written["dropped"] == report.dropped and "dropped" in report.summary()
    assert all((r.fragment_frames[0] - 0) % PARAMS.stride == 0 for r in report.index.records("test"))


def test_empty_fragment_after_cropping(tmp_path: Path) -> None:
    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=4)
    params = PairParams(fragment_frames=2, query_window=4, query_stride=1, min_overlap=None, max_depth=0.5)
    with pytest.raises(DataError, match="after cropping to 0.5 m") as caught:
        prepare_pairs("7scenes", SevenScenesReader(), root, tmp_path / "out", params, progress=False)
    assert caught.value.path == root / "frame-000000.depth.png"
    assert not (tmp_path / "out" / "index.json").exists()
    # skipping every fragment leaves no pair: an error that says why, and no index
    with pytest.raises(DataError, match=r"no pair passed the pair construction \(2 fragment\(s\).*2 bad frame\(s\) skipped"):
        prepare_pairs("7scenes", SevenScenesReader(), root, tmp_path / "out", params, on_bad_frame="skip", progress=False)
    assert not (tmp_path / "out" / "index.json").exists()


def test_rerun_is_incremental_and_identical(tmp_path: Path) -> None:
    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=8)
    _break_truncated_depth(root)
    out = tmp_path / "out"
    first = prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, on_bad_frame="skip", progress=False)
    text = first.index.path.read_text()
    assert first.reused_units == 0 and first.skipped
    second = prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, on_bad_frame="skip", progress=False)
    assert second.reused_units == 1 and second.index.path.read_text() == text
    # A reused part replays its skips: under on_bad_frame=error the same bad file is still an error.
    with pytest.raises(DataError, match="truncated"):
        prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, progress=False)
    # Fixing the input (here: a frame's pose) changes the frame list, so the part is rebuilt.
    _break_nan_pose(root)
    third = prepare_pairs("7scenes", SevenScenesReader(), root, out, PARAMS, on_bad_frame="skip", progress=False)
    assert third.reused_units == 0 and third.index.path.read_text() != text


# ---------------------------------------------------------------------------------------------- 2D3D-MATR
def write_matr(tmp_path: Path, entries: int = 3) -> tuple[Path, Path]:
    """A data folder with frames and .npy clouds, and a metadata pickle in 2D3D-MATR's format."""
    data = write_sevenscenes_sequence(tmp_path / "data" / "chess" / "seq-01", num_frames=entries + 1)
    metadata = []
    for i in range(entries):
        cloud = (render_depth(camera_pose(0), K_SMALL, SIZE_SMALL)[::8, ::8, None] * np.ones(3)).reshape(-1, 3)
        np.save(data / f"cloud-{i}.npy", cloud.astype(np.float32))
        metadata.append({
            "scene_name": "chess",
            "image_file": f"chess/seq-01/frame-{i + 1:06d}.color.png",
            "depth_file": f"chess/seq-01/frame-{i + 1:06d}.depth.png",
            "cloud_file": f"chess/seq-01/cloud-{i}.npy",
            "overlap": np.float64(0.6 + 0.1 * i),
            "cloud_to_image": (np.linalg.inv(camera_pose(i + 1)) @ camera_pose(0)).astype(np.float32),
            "frame_id": i,
        })
    pkl = tmp_path / "metadata" / "test-full.pkl"
    pkl.parent.mkdir()
    pkl.write_bytes(pickle.dumps(metadata))
    return tmp_path / "data", pkl


def test_matr_pkl_round_trip(tmp_path: Path) -> None:
    data_root, pkl = write_matr(tmp_path)
    out = tmp_path / "index"
    index = index_from_matr_pkl({"test": pkl}, data_root, out, K_SMALL, "7scenes")
    assert (out / "index.json").is_file()
    entry = json.loads((out / "index.json").read_text())["splits"]["test"][0]
    assert entry["cloud_file"] == "../data/chess/seq-01/cloud-0.npy"
    assert entry["image_file"] == "chess/seq-01/frame-000001.color.png"
    loaded = PairIndex.read(out)
    assert loaded.raw_root == data_root.resolve()
    for i, (written, read) in enumerate(zip(index.records("test"), loaded.records("test"), strict=True)):
        assert read.cloud_file.resolve() == written.cloud_file.resolve() == (data_root / f"chess/seq-01/cloud-{i}.npy").resolve()
        assert read.image_file == written.image_file and read.pair_id == written.pair_id
        np.testing.assert_allclose(read.cloud_to_image, written.cloud_to_image, atol=1e-8)
    assert [r.overlap for r in loaded.records("test")] == pytest.approx([0.6, 0.7, 0.8])

    from dmm_align.data.dataset import PairDataset

    sample = PairDataset(loaded.records("test"), SIZE_SMALL)[1]
    assert sample.points.shape[1] == 3 and sample.depth.shape == SIZE_SMALL


def _rewrite(pkl: Path, edit) -> None:  # noqa: ANN001
    entries = read_matr_pkl(pkl)
    edit(entries)
    pkl.write_bytes(pickle.dumps(entries))


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda e: e[1].pop("overlap"), r"test-full.pkl \[1\]: entry lacks overlap"),
        (lambda e: e[2].update(cloud_to_image=np.eye(4) * 2), r"test-full.pkl \[2\] cloud_to_image: pose is not rigid"),
        (lambda e: e[0].update(cloud_to_image=np.full((4, 4), np.nan)), r"\[0\] cloud_to_image: pose contains NaN"),
        (lambda e: e[1].update(overlap=1.5), r"\[1\]: overlap must lie in \[0, 1\]"),
        (lambda e: e[1].update(cloud_file="chess/seq-01/cloud-1.ply"), r"cloud-1.ply: cloud_file of .* not found"),
        (lambda e: e.append("not a dict"), r"entry 3: expected a dict"),
    ],
)
def test_matr_pkl_bad_entries(tmp_path: Path, edit, problem: str) -> None:  # noqa: ANN001
    data_root, pkl = write_matr(tmp_path)
    _rewrite(pkl, edit)
    with pytest.raises(DataError, match=problem):
        index_from_matr_pkl({"test": pkl}, data_root, tmp_path / "index", K_SMALL, "7scenes")
    assert not (tmp_path / "index" / "index.json").exists()


def test_matr_pkl_skip_and_unsafe_pickle(tmp_path: Path) -> None:
    data_root, pkl = write_matr(tmp_path)
    _rewrite(pkl, lambda e: e[1].pop("cloud_file"))
    index = index_from_matr_pkl({"test": pkl}, data_root, tmp_path / "index", K_SMALL, "7scenes", on_bad_frame="skip")
    assert [r.pair_id for r in index.records("test")] == ["chess/test-000000", "chess/test-000002"]
    assert len(index.skipped) == 1 and "[1]" in index.skipped[0]

    class Exploit:
        def __reduce__(self):  # noqa: ANN204
            return (print, ("pwned",))

    pkl.write_bytes(pickle.dumps([Exploit()]))
    with pytest.raises(DataError, match="refers to builtins.print"):
        read_matr_pkl(pkl)
    pkl.write_bytes(b"not a pickle")
    with pytest.raises(DataError, match="cannot read the metadata pickle"):
        read_matr_pkl(pkl)


def test_read_pose_lines_ignores_trailing_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "01.pose"
    path.write_text(pose_line(camera_pose(1)) + "\n\n\n")
    poses = read_pose_lines(path, 1e-3)
    assert len(poses) == 1 and np.allclose(poses[0], camera_pose(1), atol=1e-8)
