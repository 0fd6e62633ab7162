"""Tests of the synthetic-rooms benchmark: determinism, 7-Scenes layout, geometric and colour consistency."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from dmm_align.data import synthetic
from dmm_align.data.synthetic import (
    SyntheticConfig,
    build_room,
    camera_path,
    ensure_synthetic_benchmark,
    generate_synthetic_benchmark,
    room_rng,
)

# Larger steps than the default (3 cm per frame), so that frames 0 and 3 differ clearly.
TINY = SyntheticConfig(rooms_per_split=(1, 1, 1), frames_per_room=8, camera_speed=0.03)
TINY = TINY.with_image_size(160, 120)


@pytest.fixture(scope="module")
def tiny_benchmark(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_synthetic_benchmark(TINY, tmp_path_factory.mktemp("tiny") / "bench", progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(path.relative_to(root)): path.read_bytes() for path in root.rglob("*") if path.is_file()}


def _frame(sequence_dir: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns (rgb (H, W, 3) uint8, depth (H, W) metres, pose (4, 4)) of one frame."""
    stem = sequence_dir / f"frame-{index:06d}"
    bgr = cv2.imread(f"{stem}.color.png", cv2.IMREAD_COLOR)
    depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
    pose = np.loadtxt(f"{stem}.pose.txt")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth.astype(np.float64) / 1000.0, pose


def _lift(depth: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Returns camera-frame points (N, 3) of the valid pixels and their (row, col) indices (N, 2)."""
    rows, cols = np.nonzero(depth > 0)
    z = depth[rows, cols]
    x = (cols - intrinsics[0, 2]) / intrinsics[0, 0] * z
    y = (rows - intrinsics[1, 2]) / intrinsics[1, 1] * z
    return np.stack([x, y, z], axis=-1), np.stack([rows, cols], axis=-1)


def _to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def test_determinism(tiny_benchmark: Path, tmp_path: Path) -> None:
    same = SyntheticConfig(**dataclasses.asdict(TINY))
    again = generate_synthetic_benchmark(same, tmp_path / "again", progress=False)
    assert _files(again) == _files(tiny_benchmark)
    assert same.key() == TINY.key()

    reseeded = dataclasses.replace(TINY, seed=1, rooms_per_split=(1, 0, 0), frames_per_room=1)
    assert reseeded.key() != dataclasses.replace(reseeded, seed=0).key()
    other = generate_synthetic_benchmark(reseeded, tmp_path / "other", progress=False)
    frame = "room_000/seq-01/frame-000000.color.png"
    assert (other / frame).read_bytes() != (tiny_benchmark / frame).read_bytes()


def test_layout(tiny_benchmark: Path) -> None:
    splits = json.loads((tiny_benchmark / "splits.json").read_text())
    assert splits == {"train": ["room_000/seq-01"], "val": ["room_001/seq-01"], "test": ["room_002/seq-01"]}
    metadata = json.loads((tiny_benchmark / "synthetic.json").read_text())
    assert metadata["key"] == TINY.key() and metadata["format_version"] == synthetic.FORMAT_VERSION
    assert SyntheticConfig.from_mapping(metadata["config"]) == TINY

    for sequence in splits["train"] + splits["val"] + splits["test"]:
        sequence_dir = tiny_benchmark / sequence
        intrinsics = np.loadtxt(sequence_dir.parent / "camera-intrinsics.txt")
        np.testing.assert_allclose(intrinsics, TINY.intrinsics())
        np.testing.assert_allclose(intrinsics[:2, :], [[146.25, 0, 80], [0, 146.25, 60]])
        assert len(list(sequence_dir.glob("frame-*.color.png"))) == TINY.frames_per_room
        for index in range(TINY.frames_per_room):
            stem = sequence_dir / f"frame-{index:06d}"
            color = cv2.imread(f"{stem}.color.png", cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(f"{stem}.depth.png", cv2.IMREAD_UNCHANGED)
            pose = np.loadtxt(f"{stem}.pose.txt")
            assert color.shape == (120, 160, 3) and color.dtype == np.uint8
            assert depth.shape == (120, 160) and depth.dtype == np.uint16
            valid = depth > 0
            assert 0.6 < valid.mean() < 1.0  # mostly valid, with holes
            assert depth.max() <= TINY.max_depth * 1000
            assert pose.shape == (4, 4)
            np.testing.assert_allclose(pose[3], [0, 0, 0, 1])
            np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-6)
            assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0, abs=1e-6)


def test_world_clouds_agree_under_the_poses(tiny_benchmark: Path) -> None:
    sequence_dir = tiny_benchmark / "room_000" / "seq-01"
    intrinsics = np.loadtxt(tiny_benchmark / "room_000" / "camera-intrinsics.txt")
    rgb_a, depth_a, pose_a = _frame(sequence_dir, 0)
    rgb_b, depth_b, pose_b = _frame(sequence_dir, 3)
    points_a, pixels_a = _lift(depth_a, intrinsics)
    points_b, _ = _lift(depth_b, intrinsics)

    world_a, world_b = _to_world(points_a, pose_a), _to_world(points_b, pose_b)
    posed = np.median(cKDTree(world_b).query(world_a)[0])
    unposed = np.median(cKDTree(points_b).query(points_a)[0])
    assert posed < 0.02
    assert unposed > 2 * posed

    # Colour: project frame-0 points into frame 3 and keep those frame 3 sees (depth agrees).
    in_b = _to_world(world_a, np.linalg.inv(pose_b))
    cols = np.rint(in_b[:, 0] / in_b[:, 2] * intrinsics[0, 0] + intrinsics[0, 2]).astype(int)
    rows = np.rint(in_b[:, 1] / in_b[:, 2] * intrinsics[1, 1] + intrinsics[1, 2]).astype(int)
    height, width = depth_b.shape
    inside = (in_b[:, 2] > 0) & (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    rows, cols, in_b, pixels_a = rows[inside], cols[inside], in_b[inside], pixels_a[inside]
    depth_residual = np.abs(depth_b[rows, cols] - in_b[:, 2])
    visible = depth_residual < 0.05
    assert visible.sum() > 0.4 * depth_a.size
    assert np.median(depth_residual[visible]) < 0.025  # sensor noise (about 1.5 mm * z^2) on both sides
    colors_a = rgb_a[pixels_a[visible, 0], pixels_a[visible, 1]].astype(float)
    colors_b = rgb_b[rows[visible], cols[visible]].astype(float)
    same_point = np.median(np.abs(colors_a - colors_b))
    shuffled = np.median(np.abs(colors_a - np.random.default_rng(0).permutation(colors_b)))
    assert same_point < 6.0
    assert shuffled > 3 * same_point


def test_ensure_generates_once_and_ignores_leftovers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = SyntheticConfig(rooms_per_split=(1, 0, 0), frames_per_room=2).with_image_size(64, 48)
    leftover = tmp_path / f".synthetic-{config.key()}.tmp-interrupted"
    (leftover / "room_000" / "seq-01").mkdir(parents=True)
    (leftover / "splits.json").write_text("{}")
    calls = []
    generate = synthetic.generate_synthetic_benchmark

    def counting_generate(*args, **kwargs):
        calls.append(args)
        return generate(*args, **kwargs)

    monkeypatch.setattr(synthetic, "generate_synthetic_benchmark", counting_generate)
    first = ensure_synthetic_benchmark(config, tmp_path, progress=False)
    assert first == tmp_path / f"synthetic-{config.key()}"
    assert (first / "synthetic.json").is_file() and len(calls) == 1
    stamp = (first / "synthetic.json").stat().st_mtime_ns
    assert ensure_synthetic_benchmark(config, tmp_path, progress=False) == first
    assert len(calls) == 1 and (first / "synthetic.json").stat().st_mtime_ns == stamp
    assert not [path for path in tmp_path.iterdir() if path.name.startswith(".") and path != leftover]


def test_ensure_rejects_an_incomplete_target(tmp_path: Path) -> None:
    config = SyntheticConfig(rooms_per_split=(1, 0, 0), frames_per_room=1).with_image_size(64, 48)
    (tmp_path / f"synthetic-{config.key()}" / "room_000").mkdir(parents=True)
    with pytest.raises(FileExistsError, match="synthetic.json"):
        ensure_synthetic_benchmark(config, tmp_path, progress=False)


def test_generate_refuses_a_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "something").write_text("x")
    with pytest.raises(FileExistsError):
        generate_synthetic_benchmark(TINY, tmp_path, progress=False)


@pytest.mark.parametrize("seed", range(5))
def test_rooms_have_enough_primitives_and_a_clear_camera_path(seed: int) -> None:
    config = SyntheticConfig(seed=seed)
    room = build_room(room_rng(config, 0, 0), config)
    assert len(room.furniture) >= config.min_primitives
    assert sum(primitive.is_shell for primitive in room.primitives) == 6
    low, high = np.asarray(config.room_size_min), np.asarray(config.room_size_max)
    assert np.all((low <= room.size) & (room.size <= high))

    poses = camera_path(room_rng(config, 0, 1), room, 200, config)
    xmin, xmax, ymin, ymax = room.camera_region
    positions = poses[:, :3, 3]
    assert np.all((xmin <= positions[:, 0]) & (positions[:, 0] <= xmax))
    assert np.all((ymin <= positions[:, 1]) & (positions[:, 1] <= ymax))
    assert np.all((config.camera_height[0] <= positions[:, 2]) & (positions[:, 2] <= config.camera_height[1]))
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=-1)
    relative = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
    angles = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert steps.max() < 0.04 and angles.max() < 3.0
    assert np.all(poses[:, 2, 2] < 0)  # OpenCV z (viewing direction) points slightly down


def test_config_from_mapping() -> None:
    config = SyntheticConfig.from_mapping(
        {"_target_": "x", "image_width": 320, "image_height": 240, "rooms_per_split": [2, 1, 1]}
    )
    assert config.rooms_per_split == (2, 1, 1)
    assert (config.fx, config.fy, config.cx, config.cy) == (292.5, 292.5, 160.0, 120.0)
    assert SyntheticConfig.from_mapping({"image_width": 320, "fx": 300.0, "cx": 150.0}).fx == 300.0
    with pytest.raises(ValueError, match="frames_per_rom"):
        SyntheticConfig.from_mapping({"frames_per_rom": 3})
    with pytest.raises(ValueError, match="with_image_size"):
        SyntheticConfig(image_width=160, image_height=120)
    assert SyntheticConfig().key() == SyntheticConfig(fx=585, room_size_min=[3, 3, 2.4]).key()
    assert SyntheticConfig().key() != SyntheticConfig(frames_per_room=7).key()
    assert len(SyntheticConfig().key()) == 12


def test_shared_rooms_hold_one_sequence_per_split(tmp_path: Path) -> None:
    shared = dataclasses.replace(TINY, shared_rooms=1, rooms_per_split=(0, 1, 0), frames_per_room=3)
    bench = generate_synthetic_benchmark(shared, tmp_path / "shared", progress=False)
    splits = json.loads((bench / "splits.json").read_text())
    assert splits == {"train": ["room_000/seq-01"], "val": ["room_000/seq-02", "room_001/seq-01"],
                      "test": ["room_000/seq-03"]}
    assert sorted(path.name for path in (bench / "room_000").glob("seq-*")) == ["seq-01", "seq-02", "seq-03"]

    # a shared room's training sequence is the train-only room of the same number, byte for byte
    alone = generate_synthetic_benchmark(dataclasses.replace(shared, shared_rooms=0, rooms_per_split=(1, 0, 0)),
                                         tmp_path / "alone", progress=False)
    assert _files(bench / "room_000" / "seq-01") == _files(alone / "room_000" / "seq-01")
    # the other sequences are other camera paths through the same part of the room: they start at the
    # training path's orbit angle and move the same way round
    room = build_room(room_rng(shared, 0, 0), shared)
    xmin, xmax, ymin, ymax = room.camera_region
    center = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    paths = {seq: np.stack([_frame(bench / "room_000" / seq, i)[2] for i in range(3)]) for seq in ("seq-01", "seq-02")}
    angles = {seq: np.unwrap(np.arctan2(poses[:, 1, 3] - center[1], poses[:, 0, 3] - center[0]))
              for seq, poses in paths.items()}
    assert not np.allclose(paths["seq-01"], paths["seq-02"], atol=1e-3)
    assert abs(angles["seq-01"][0] - angles["seq-02"][0]) < 0.5
    assert np.sign(angles["seq-01"][-1] - angles["seq-01"][0]) == np.sign(angles["seq-02"][-1] - angles["seq-02"][0])

    metadata = json.loads((bench / "synthetic.json").read_text())
    assert metadata["rooms"]["room_000"]["num_frames"] == 9
    assert SyntheticConfig.from_mapping(metadata["config"]) == shared
    # the field's default leaves the key of benchmarks generated before it unchanged
    assert SyntheticConfig().key() == "0ce3d7afa7ea"
    assert shared.key() != dataclasses.replace(shared, shared_rooms=0).key()
    with pytest.raises(ValueError, match="at least one room"):
        SyntheticConfig(rooms_per_split=(0, 0, 0))
