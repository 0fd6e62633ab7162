"""``dmm-align prepare`` in-process: a fixture dataset, released 2D3D-MATR metadata, and bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from dmm_align.cli.main import main
from dmm_align.data.index import PairIndex
from test_readers import (
    _break_nan_pose,
    _break_truncated_depth,
    replace_pose_line,
    write_matr,
    write_rgbdv2,
    write_sevenscenes_flat,
    write_sevenscenes_official,
)

FAST = ["--fragment-frames", "2", "--query-window", "4", "--query-stride", "1", "--no-progress"]


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["prepare", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_prepare_official_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_sevenscenes_official(tmp_path / "raw", num_frames=4)
    out = tmp_path / "out"
    code, stdout, stderr = run(["7scenes", "--root", str(root), "--out", str(out), *FAST], capsys)
    assert code == 0, stderr
    index = PairIndex.read(out)
    assert set(index.splits) == {"train", "val", "test"}
    total = sum(len(records) for records in index.splits.values())
    assert re.search(rf"prepared 7scenes: {total} pairs \(train: \d+, val: \d+, test: \d+\) in [\d.]+ s", stdout)
    assert index.params["pairs"]["min_overlap"] == 0.5  # the 7-Scenes default
    assert all(r.overlap >= 0.5 for records in index.splits.values() for r in records)
    text = (out / "index.json").read_text()
    code, stdout, _ = run(["7scenes", "--root", str(root), "--out", str(out), *FAST], capsys)
    assert code == 0 and "reused 3" in stdout and (out / "index.json").read_text() == text


def test_prepare_split_file_and_min_overlap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_sevenscenes_flat(tmp_path / "kitchen", num_frames=8)
    split_file = tmp_path / "splits.json"
    split_file.write_text(json.dumps({"train": ["kitchen:0-3"], "val": ["kitchen:4-7"]}))
    out = tmp_path / "out"
    argv = ["7scenes", "--root", str(root), "--out", str(out), "--split-file", str(split_file), "--min-overlap", "none"]
    code, stdout, stderr = run([*argv, *FAST], capsys)
    assert code == 0, stderr
    index = PairIndex.read(out)
    assert index.params["pairs"]["min_overlap"] is None
    assert {r.query_frame for r in index.records("train")} <= {0, 1, 2, 3}
    assert {r.query_frame for r in index.records("val")} <= {4, 5, 6, 7}
    split_file.write_text(json.dumps({"train": ["nowhere/seq-01"]}))
    code, _, stderr = run([*argv, *FAST], capsys)
    assert code == 2 and "nowhere/seq-01" in stderr


def test_prepare_rgbdv2_defaults(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    k = np.array([[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])
    root = write_rgbdv2(tmp_path / "raw", scenes=(11,), num_frames=3, intrinsics=k, size=(480, 640))
    out = tmp_path / "out"
    code, stdout, stderr = run(["rgbdv2", "--root", str(root), "--out", str(out), *FAST], capsys)
    assert code == 0, stderr
    index = PairIndex.read(out)
    assert list(index.splits) == ["test"] and index.records("test")
    assert index.params["pairs"]["min_overlap"] is None
    np.testing.assert_allclose(index.records("test")[0].intrinsics, k)


def test_bad_input_exits_2_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=6)
    bad_pose = _break_nan_pose(root)
    bad_depth = _break_truncated_depth(root)
    out = tmp_path / "out"
    code, stdout, stderr = run(["7scenes", "--root", str(root), "--out", str(out), *FAST], capsys)
    assert code == 2
    assert stderr.startswith(f"error: {bad_pose}: ") and stderr.count("\n") == 1 and "Traceback" not in stderr
    assert not (out / "index.json").exists()
    code, stdout, stderr = run(["7scenes", "--root", str(root), "--out", str(out), "--on-bad-frame", "skip", *FAST], capsys)
    assert code == 0, stderr
    summary, _, listed = stdout.partition("skipped 2 bad frame(s), fragment(s) or entries:\n")
    assert "skipped 2 bad frame(s)" in summary and "dropped 2 fragment(s)" in summary
    listed, _, dropped = listed.partition("dropped 2 fragment(s) holding them, with the pairs they would have made:\n")
    assert listed.splitlines() == [f"  {bad_pose}: pose contains NaN or inf",
                                   f"  {bad_depth}: PNG file is truncated (no IEND chunk at its end)"]
    assert dropped.splitlines() == [f"  {root}: fragment of frames 0-1 dropped (PNG file is truncated (no IEND chunk at its end))",
                                    f"  {root}: fragment of frames 4-5 dropped (frame(s) 4 skipped)"]


def test_bad_rgbdv2_pose_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = write_rgbdv2(tmp_path / "raw", num_frames=4, images=False)
    pose_file = replace_pose_line(root, 2, "1 0 0 0 0.5")
    code, _, stderr = run(["rgbdv2", "--root", str(root), "--out", str(tmp_path / "out"), *FAST], capsys)
    assert code == 2
    assert stderr == f"error: {pose_file}: line 2: expected 7 fields (qw qx qy qz tx ty tz), got 5\n"


def test_missing_root_and_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = run(["7scenes", "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "--root is required" in stderr
    code, _, stderr = run(["7scenes", "--root", str(tmp_path / "absent"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and stderr == f"error: {tmp_path / 'absent'}: dataset folder not found\n"


def test_matr_import(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data_root, pkl = write_matr(tmp_path)
    (data_root / "camera-intrinsics.txt").write_text("150 0 80\n0 150 60\n0 0 1\n")
    out = tmp_path / "index"
    code, stdout, stderr = run(["7scenes", "--matr-pkl", f"test={pkl}", "--root", str(data_root), "--out", str(out)], capsys)
    assert code == 0, stderr
    assert re.search(r"imported 3 pairs \(test: 3\) from 2D3D-MATR metadata in [\d.]+ s", stdout)
    index = PairIndex.read(out)
    assert index.raw_root == data_root.resolve() and all(r.cloud_file.is_file() for r in index.records("test"))
    np.testing.assert_allclose(index.records("test")[0].intrinsics[0, 0], 150.0)  # the file beats the default
    (data_root / "camera-intrinsics.txt").unlink()
    code, _, stderr = run(["7scenes", "--matr-pkl", f"test={pkl}", "--root", str(data_root), "--out", str(out)], capsys)
    assert code == 0, stderr
    np.testing.assert_allclose(PairIndex.read(out).records("test")[0].intrinsics[0, 0], 585.0)  # the 7-Scenes default
    code, _, stderr = run(["7scenes", "--matr-pkl", f"test={tmp_path / 'no.pkl'}", "--out", str(out)], capsys)
    assert code == 2 and stderr == f"error: {tmp_path / 'no.pkl'}: metadata file not found\n"


def test_help_explains_layouts(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["prepare", "--help"])
    assert exited.value.code == 0
    text = capsys.readouterr().out
    for needle in ("imgs/scene_XX", "pc/XX.pose", "seq-XX/frame-NNNNNN", "TrainSplit.txt", "--matr-pkl", "synthetic"):
        assert needle in text


def test_dataset_config_supplies_defaults(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    conf = tmp_path / "conf" / "data"
    conf.mkdir(parents=True)
    (conf / "7scenes.yaml").write_text(
        "intrinsics: [[150, 0, 80], [0, 150, 60], [0, 0, 1]]\n"
        "reader:\n  _target_: dmm_align.data.sevenscenes_official.SevenScenesDataset\n  intrinsics: ${data.intrinsics}\n"
        "pairs:\n  fragment_frames: 2\n  voxel_size: 0.05\n  min_overlap: 0.2\n"
        "pose_tolerance: 0.01\non_bad_frame: skip\n"
    )
    monkeypatch.setattr("dmm_align.paths.CONF_DIR", tmp_path / "conf")
    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=6)
    (root / "camera-intrinsics.txt").unlink()  # so the config's intrinsics are used
    _break_nan_pose(root)
    out = tmp_path / "out"
    code, stdout, stderr = run(["7scenes", "--root", str(root), "--out", str(out), "--voxel-size", "0.04",
                                "--no-progress"], capsys)
    assert code == 0, stderr
    index = PairIndex.read(out)
    params = index.params["pairs"]
    assert (params["fragment_frames"], params["voxel_size"], params["min_overlap"]) == (2, 0.04, 0.2)
    assert len(index.skipped) == 1 and "skipped 1" in stdout  # on_bad_frame: skip from the config
    np.testing.assert_allclose(index.records("test")[0].intrinsics[0, 0], 150.0)


def test_rerun_reads_again_a_frame_changed_since(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A finished part is reused only while its input files are unchanged: a frame damaged after a
    prepare fails the next one, and once repaired it passes again."""
    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=6)
    out = tmp_path / "out"
    argv = ["7scenes", "--root", str(root), "--out", str(out), *FAST]
    assert run(argv, capsys)[0] == 0
    depth = root / "frame-000001.depth.png"
    good = depth.read_bytes()
    bad_depth = _break_truncated_depth(root)
    code, _, stderr = run(argv, capsys)
    assert code == 2 and stderr.startswith(f"error: {bad_depth}: PNG file is truncated")
    depth.write_bytes(good)
    code, stdout, stderr = run(argv, capsys)
    assert code == 0, stderr
    assert "reused" not in stdout  # the repaired frame's part is prepared again



def test_metrics_json_records_what_prepare_skipped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from conftest import run_task

    root = write_sevenscenes_flat(tmp_path / "raw", num_frames=6)
    bad_pose = _break_nan_pose(root)
    out = tmp_path / "out"
    assert run(["7scenes", "--root", str(root), "--out", str(out), "--on-bad-frame", "skip", *FAST], capsys)[0] == 0
    run_task("eval", ["model=oracle", "data=7scenes", f"data.root={out}", "test_ransac_iterations=200"], tmp_path / "run")
    data = json.loads((tmp_path / "run" / "metrics.json").read_text())["data"]
    assert data["skipped_frames"] == 1 and data["skipped"] == [f"{bad_pose}: pose contains NaN or inf"]
    assert data["dropped_fragments"] == 1 and "fragment of frames 4-5 dropped" in data["dropped"][0]
