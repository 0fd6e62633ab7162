"""``dmm_align.register`` and ``dmm-align register``: a pose for a user's own data.

One tiny ``matr_baseline`` (the widths of ``tests/stage_inputs.py``, random weights) saved as a dmm-align
checkpoint, and one pair written to disk as a prepared folder (index.json, a colour PNG, a depth PNG, an .npy
cloud of a slanted plane with more points than the point cap), so the DataModule serves it as ``dmm-align
eval`` would and ``register`` reads the same files as a user would.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dmm_align.calibration import (
    Calibration,
    calibrate_checkpoint,
    calibration_path,
    file_sha256,
    fit_calibration,
    read_calibration,
    write_calibration,
)
from dmm_align.cli.main import main
from dmm_align.data.errors import DataError
from dmm_align.data.index import PairIndex, PairRecord
from dmm_align.inference import read_intrinsics_file, register
from stage_inputs import TINY_SCALE, _plane

NUM_POINTS = 2600  # above TINY_SCALE's point cap (2000): the random cap is part of what must agree
K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def _write_pair(root: Path) -> PairRecord:
    depth, points_cloud, cloud_to_image = _plane(0, 0.002, NUM_POINTS)
    rng = np.random.default_rng(3)
    texture = cv2.resize(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_LINEAR)
    cv2.imwrite(str(root / "frame-000010.color.png"), texture)
    cv2.imwrite(str(root / "frame-000010.depth.png"), (depth.numpy() * 1000).astype(np.uint16))
    (root / "clouds").mkdir()
    np.save(root / "clouds" / "fragment-000000.npy", points_cloud.numpy().astype(np.float32))
    return PairRecord(
        pair_id="plane/seq-01/f000000-q000010", scene_name="plane",
        image_file=root / "frame-000010.color.png", depth_file=root / "frame-000010.depth.png",
        cloud_file=root / "clouds" / "fragment-000000.npy", overlap=1.0,
        cloud_to_image=cloud_to_image.numpy().astype(np.float64), intrinsics=K,
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny checkpoint whose stored data config is a one-pair prepared folder (train = val = test)."""
    from dmm_align.config import compose
    from dmm_align.tasks import build_model

    root = tmp_path_factory.mktemp("register")
    data = root / "pairs"
    data.mkdir()
    record = _write_pair(data)
    PairIndex("plane", data, data, {}, {"train": [record], "val": [record], "test": [record]}).write()
    cfg = compose("train", [
        "model=matr_baseline", *TINY_SCALE, "data=synthetic", f"data.root={data}", "data.progress=false",
        f"paths.run_dir={root / 'run'}", "protocol.ransac_iterations=2000", "seed=0",
        # random weights: no cosine reaches the preset's 0.75, so keep the 100 best (as the *_top100 budgets)
        "model.extraction.threshold=0", "model.extraction.max_correspondences=100",
    ])
    torch.manual_seed(0)
    model = build_model(cfg)
    ckpt = root / "tiny.ckpt"
    torch.save({"dmm_align_config": model.run_config, "dmm_align_config_version": 2,
                "state_dict": model.state_dict()}, ckpt)
    (root / "K.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    return {"root": root, "ckpt": ckpt, "cfg": cfg, "record": record, "K": root / "K.txt"}


def _cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    code = main(["register", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _args(tiny: dict, **replace: str) -> list[str]:
    record = tiny["record"]
    values = {"--image": str(record.image_file), "--cloud": str(record.cloud_file), "--intrinsics": str(tiny["K"]),
              "--ckpt": str(tiny["ckpt"]), "--device": "cpu", **replace}
    return [item for pair in values.items() for item in pair]


def test_register_and_eval_give_the_same_pose_on_the_same_pair(tiny: dict) -> None:
    """``model_step`` on the batch the DataModule builds for the pair vs ``register`` on the pair's files.

    They agree because the preprocessing is the same code (the dataset's image reader and normalization,
    ``collate_pairs``; the cloud, already at the training voxel, is used as given and capped by ``cap_points``
    with the dataset's draw for pair 0, ``[data.seed, 0, 0]``), the stages are deterministic, and the pose
    solver seeds OpenCV's RANSAC before each call (seed 0) with the same iterations.
    """
    from hydra.utils import instantiate

    from dmm_align.data.dataset import collate_pairs
    from dmm_align.tasks import load_model_from_checkpoint

    model = load_model_from_checkpoint(tiny["ckpt"])
    datamodule = instantiate(tiny["cfg"].data, _convert_="partial")
    dataset = datamodule.dataset("test")
    assert len(dataset[0].points) == 2000 < NUM_POINTS
    model.eval()
    with torch.no_grad():
        evaluated = model.model_step(collate_pairs([dataset[0]]), "test")
    record = tiny["record"]
    result = register(record.image_file, record.cloud_file, record.intrinsics, model, seed=[0, 0, 0])

    found = evaluated.correspondences
    keep = found.weights > 0
    assert len(result.correspondences) == int(keep.sum()) >= 4
    assert np.array_equal(result.correspondences.pixels, found.pixels[keep].double().numpy())
    assert np.array_equal(result.correspondences.points, found.points[keep].double().numpy())
    assert result.success is bool(evaluated.pose.success[0]) is True
    assert result.num_inliers == int(evaluated.pose.num_inliers[0]) == int(result.correspondences.inliers.sum())
    assert np.array_equal(result.transform, evaluated.pose.transform[0].double().numpy())
    assert model.training is False  # register leaves the model's mode as it found it

    # the same from arrays (image as RGB, the cloud as loaded) and from a checkpoint path
    image = cv2.cvtColor(cv2.imread(str(record.image_file)), cv2.COLOR_BGR2RGB)
    from_arrays = register(image, np.load(record.cloud_file), K, tiny["ckpt"], seed=[0, 0, 0])
    assert np.array_equal(from_arrays.transform, result.transform)
    assert from_arrays.confidence is None and from_arrays.calibration == "uncalibrated"
    rotation = result.transform[:3, :3]
    w, x, y, z = result.quaternion
    assert w >= 0 and np.isclose(np.linalg.norm(result.quaternion), 1.0)
    assert np.allclose(rotation[0, 1], 2 * (x * y - w * z), atol=1e-6)


def test_the_cli_prints_a_pose_and_json_parses(tiny: dict, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, err = _cli(capsys, *_args(tiny), "--viz", str(tmp_path / "viz.png"))
    assert code == 0, err
    assert "cloud-to-camera transform" in out and "quaternion (w, x, y, z)" in out and "RANSAC inliers" in out
    assert "confidence: uncalibrated" in out
    assert (tmp_path / "viz.png").stat().st_size > 0

    code, out, err = _cli(capsys, *_args(tiny), "--json")
    assert code == 0, err
    payload = json.loads(out)
    assert np.asarray(payload["transform"]).shape == (4, 4) and len(payload["quaternion_wxyz"]) == 4
    assert {"success", "translation", "num_inliers", "inlier_ratio", "num_correspondences", "confidence"} <= set(payload)


@pytest.mark.parametrize(
    ("kind", "expected"),
    [
        ("missing image", "file not found"),
        ("unreadable image", "cannot be decoded as an image"),
        ("intrinsics shape", "intrinsics must be a 3x3 matrix or 4 numbers"),
        ("empty cloud", "point cloud is empty"),
        ("NaN cloud", "point cloud contains NaN or inf"),
        ("missing checkpoint", "file not found"),
        ("foreign checkpoint", "cannot load the checkpoint"),
    ],
)
def test_bad_input_is_one_clear_message_and_exit_2(
    tiny: dict, capsys: pytest.CaptureFixture[str], tmp_path: Path, kind: str, expected: str
) -> None:
    bad = {
        "missing image": ("--image", tmp_path / "nope.png"),
        "unreadable image": ("--image", tmp_path / "noise.jpg"),
        "intrinsics shape": ("--intrinsics", tmp_path / "K5.txt"),
        "empty cloud": ("--cloud", tmp_path / "empty.ply"),
        "NaN cloud": ("--cloud", tmp_path / "nan.npy"),
        "missing checkpoint": ("--ckpt", tmp_path / "nope.ckpt"),
        "foreign checkpoint": ("--ckpt", tmp_path / "foreign.ckpt"),
    }
    (tmp_path / "noise.jpg").write_bytes(b"\x00" * 64 + b"\xff\xd9")  # complete-looking, not decodable
    (tmp_path / "K5.txt").write_text("585 585 320 240 1\n")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    cloud = np.ones((50, 3), dtype=np.float32)
    cloud[7, 2] = np.nan
    np.save(tmp_path / "nan.npy", cloud)
    torch.save({"state_dict": {}}, tmp_path / "foreign.ckpt")
    flag, path = bad[kind]
    code, out, err = _cli(capsys, *_args(tiny, **{flag: str(path)}))
    assert code == 2 and out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert str(path) in err and expected in err


def test_a_failed_registration_is_reported_not_raised(tiny: dict, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    np.save(tmp_path / "three.npy", np.array([[0, 0, 2.0], [0.5, 0, 2.0], [0, 0.5, 2.0]], dtype=np.float32))
    code, out, err = _cli(capsys, *_args(tiny, **{"--cloud": str(tmp_path / "three.npy")}), "--json")
    assert code == 0, err
    payload = json.loads(out)
    assert payload["success"] is False and payload["transform"] == np.eye(4).tolist()
    assert "only 3 point(s)" in err  # warned, not raised


def test_intrinsics_as_four_numbers_or_a_matrix(tmp_path: Path) -> None:
    (tmp_path / "k4.txt").write_text("585 585 320 240\n")
    (tmp_path / "k9.txt").write_text("585 0 320\n0 585 240\n0 0 1\n")
    assert np.array_equal(read_intrinsics_file(tmp_path / "k4.txt"), read_intrinsics_file(tmp_path / "k9.txt"))
    (tmp_path / "bottom.txt").write_text("585 0 320\n0 585 240\n0 1 1\n")
    with pytest.raises(DataError, match="third row"):
        read_intrinsics_file(tmp_path / "bottom.txt")


def test_the_calibration_round_trips_and_is_plain_json(tmp_path: Path) -> None:
    inliers = [5, 8, 12, 15, 20, 25, 30, 40, 60, 80, 3, 0]
    registered = [False, False, False, True, False, True, True, True, True, True, False, False]
    success = [True] * 11 + [False]
    calibration = fit_calibration(inliers, registered, success, source={"what": "test"})
    assert calibration.slope > 0 and calibration.num_samples == 11 and calibration.num_failed == 1
    assert calibration.probability(10) < calibration.probability(40) and calibration.probability(40, success=False) == 0
    path = write_calibration(tmp_path / "m.ckpt.calibration.json", calibration)
    assert read_calibration(path) == calibration
    assert json.loads(path.read_text())["format"] == "dmm-align-register-calibration"
    # all of one kind (no slope to learn): finite, monotone, in (0, 1)
    flat = fit_calibration([10, 20, 30], [False, False, False])
    assert 0 < flat.probability(30) < 0.5 and flat.slope >= 0
    for text, message in (("[1, 2]", "JSON object"), ('{"format": "pickle"}', "not a dmm-align"), ("{", "not valid JSON")):
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(DataError, match=message):
            read_calibration(tmp_path / "bad.json")


def test_register_reads_the_calibration_beside_the_checkpoint(tiny: dict, tmp_path: Path) -> None:
    record = tiny["record"]
    ckpt = tmp_path / "copy.ckpt"
    ckpt.write_bytes(tiny["ckpt"].read_bytes())
    calibration, rows, path = calibrate_checkpoint(ckpt, seeds=[0])
    assert path == calibration_path(ckpt) and len(rows) == 1 and calibration.checkpoint_sha256 == file_sha256(ckpt)
    assert calibration.reference_clouds is not None and calibration.reference_clouds.num_clouds == 1
    result = register(record.image_file, record.cloud_file, K, ckpt)
    assert result.calibration == str(path)
    assert result.confidence == pytest.approx(calibration.probability(result.num_inliers, result.success))
    # a calibration of another checkpoint file is not used
    stale = Calibration(**{**calibration.__dict__, "checkpoint_sha256": "0" * 64})
    write_calibration(path, stale)
    result = register(record.image_file, record.cloud_file, K, ckpt)
    assert result.confidence is None and any("SHA-256 differs" in note for note in result.warnings)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message where CUDA is absent")
def test_cuda_without_a_gpu_is_a_clear_error(tiny: dict, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _cli(capsys, *_args(tiny, **{"--device": "cuda"}))
    assert code == 2 and err.startswith("error: device cuda: no CUDA device")
