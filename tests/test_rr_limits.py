"""``benchmarks/rr_limits.py``: the correspondence sets it solves from and the reason it gives a failed pair."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from dmm_align.geometry.se3 import make_transform
from dmm_align.metrics.registration import THRESHOLD_PRESETS
from dmm_align.models.pose_solvers import RansacP3P
from dmm_align.paths import REPO_ROOT
from dmm_align.types import Correspondences

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import rr_limits  # noqa: E402

K = torch.tensor([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
HEIGHT, WIDTH = 240, 320


def _scene(exact: int, wrong: int, seed: int = 0) -> tuple[Correspondences, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``exact`` correct and ``wrong`` random correspondences of points on a wall 2 m in front of the camera
    (the depth map is that wall), under a GT pose that is far from the identity."""
    generator = torch.Generator().manual_seed(seed)
    angle = math.radians(25.0)
    rotation = torch.tensor([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                             [-math.sin(angle), 0.0, math.cos(angle)]], dtype=torch.float64)
    cloud_to_image = make_transform(rotation, torch.tensor([0.3, -0.1, 0.5], dtype=torch.float64))
    count = exact + wrong
    pixels = torch.rand(count, 2, generator=generator, dtype=torch.float64) * torch.tensor([WIDTH - 1.0, HEIGHT - 1.0])
    camera = torch.cat([(pixels - K[:2, 2]) / K[0, 0] * 2.0, torch.full((count, 1), 2.0, dtype=torch.float64)], 1)
    image_to_cloud = torch.linalg.inv(cloud_to_image)
    points = camera @ image_to_cloud[:3, :3].T + image_to_cloud[:3, 3]
    wrong_pixels = torch.rand(wrong, 2, generator=generator, dtype=torch.float64) * torch.tensor([WIDTH - 1.0, HEIGHT - 1.0])
    pixels = torch.cat([pixels[:exact], wrong_pixels])
    corr = Correspondences(pixels.float(), points.float(), torch.ones(count), torch.zeros(count, dtype=torch.long))
    depth = torch.full((HEIGHT, WIDTH), 2.0)
    return corr, depth, cloud_to_image, points.float()


def _limits(exact: int, wrong: int) -> dict:
    corr, depth, cloud_to_image, points = _scene(exact, wrong)
    return rr_limits.pair_limits(corr, K.float(), depth, cloud_to_image, points, RansacP3P(iterations=2000),
                                 THRESHOLD_PRESETS["matr"], 8.0, 2000)


def test_a_pair_with_a_clear_consensus_registers_from_every_set() -> None:
    row = _limits(exact=60, wrong=40)
    assert row["registered_protocol"] and row["registered_gt_consensus"] and row["registered_inliers"]
    assert row["reason"] is None and row["rmse_protocol"] < 0.01
    assert row["protocol_error"]["rotation_deg"] < 0.5 and max(map(abs, row["protocol_error"]["camera_shift_m"])) < 0.01
    assert row["correspondences"] == 100 and 60 <= row["gt_consensus"] < 100 and row["inliers"] >= 60
    assert row["found_consensus"] >= 60
    assert row["gt_consensus_spread_px"] > 50  # spread over a 320 x 240 image
    assert row["depth_offset_gt_consensus_m"] == pytest.approx(0.0, abs=1e-3)  # on the wall the depth map sees


def test_a_pair_without_enough_correct_matches_fails_for_too_few() -> None:
    row = _limits(exact=3, wrong=97)
    assert not row["registered_protocol"] and not row["registered_gt_consensus"]
    assert row["gt_consensus"] < rr_limits.MIN_CONSENSUS and row["reason"] == "too_few"


@pytest.mark.parametrize(("gt", "gt_registers", "found", "rmse", "reason"), [
    (3, False, 20, 0.5, "too_few"),
    (40, False, 10, 0.5, "imprecise"),
    (40, True, 10, 0.15, "search"),
    (40, True, 10, None, "search"),  # no pose at all
    (40, True, 40, 0.15, "biased"),
    (40, True, 60, 0.5, "outliers"),
])
def test_the_first_reason_that_holds(gt: int, gt_registers: bool, found: int, rmse: float | None, reason: str) -> None:
    row = {"gt_consensus": gt, "registered_gt_consensus": gt_registers, "found_consensus": found, "rmse_protocol": rmse}
    assert rr_limits.failure_reason(row, rmse_m=0.1) == reason


def test_the_summary_counts_reasons_and_rr_per_set(tmp_path: Path) -> None:
    def row(protocol: bool, gt: bool, reason: str | None) -> dict:
        return {"pair_id": "p", "correspondences": 100, "inliers": 30, "gt_consensus": 25, "found_consensus": 20,
                "gt_consensus_spread_px": 40.0, "inlier_radial_scale": 0.95,
                "depth_offset_gt_consensus_m": 0.0, "depth_offset_pulled_m": -0.04, "registered_protocol": protocol,
                "registered_gt_consensus": gt,
                "registered_inliers": gt, "reason": reason, "rmse_protocol": 0.05 if protocol else 0.15,
                "protocol_error": {"rotation_deg": 1.0, "camera_shift_m": [0.01, -0.02, 0.03]}}

    pairs = [row(True, True, None), row(False, True, "search"), row(False, True, "search"), row(False, False, "imprecise")]
    record = rr_limits.summarize(Path("run/checkpoints/last.ckpt"), "matr_baseline", 0, pairs, 1.0, 2000, "abc1234")
    assert record["RR"] == {"protocol": 0.25, "gt_consensus": 0.75, "inliers": 0.75}
    assert record["reasons"] == {"too_few": 0, "imprecise": 1, "search": 2, "biased": 0, "outliers": 0}
    assert record["registered"]["pairs"] == 1 and record["failed"]["pairs"] == 3
    rr_limits.write_markdown([record], tmp_path / "rr_limits.md")
    text = (tmp_path / "rr_limits.md").read_text()
    assert "| `run/checkpoints/last.ckpt` | matr_baseline | 0 | 4 | 25.0 | 75.0 | 75.0 | 0 | 1 | 2 | 0 | 0 |" in text
    assert "| `run/checkpoints/last.ckpt` | failed | 3 | 100 | 30 | 25 | 20 | 40 | 0.950 | +1.0 / -2.0 / +3.0 | +0.0 / -4.0 |" in text


def test_a_missing_checkpoint_is_named_before_anything_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        rr_limits.main([str(tmp_path / "nope.ckpt"), "--out", str(tmp_path)])
    assert "nope.ckpt: no such checkpoint" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_an_override_without_a_value_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"not read")
    with pytest.raises(SystemExit):
        rr_limits.main([str(ckpt), "--set", "data.max_pairs.test", "--out", str(tmp_path)])
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_the_pose_error_is_in_the_gt_camera_axes() -> None:
    _, _, cloud_to_image, _ = _scene(10, 0)
    forward = make_transform(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, -0.05], dtype=torch.float64))
    error = rr_limits.pose_error(forward @ cloud_to_image, cloud_to_image)  # the camera 5 cm further forward
    assert error["rotation_deg"] == pytest.approx(0.0, abs=1e-6)
    assert error["camera_shift_m"] == pytest.approx([0.0, 0.0, 0.05], abs=1e-9)


def test_the_radial_scale_reads_a_shorter_colour_focal_length() -> None:
    corr, _, cloud_to_image, _ = _scene(40, 0)
    centre = K[:2, 2].float()
    assert rr_limits.radial_scale(corr, cloud_to_image, K.float()) == pytest.approx(1.0, abs=1e-4)
    shrunk = Correspondences(centre + 0.9 * (corr.pixels - centre), corr.points, corr.weights, corr.batch_index)
    assert rr_limits.radial_scale(shrunk, cloud_to_image, K.float()) == pytest.approx(0.9, abs=1e-4)


def test_depth_offsets_are_negative_in_front_of_the_surface() -> None:
    corr, depth, cloud_to_image, _ = _scene(10, 0)
    offsets = rr_limits.depth_offsets(corr, cloud_to_image, depth + 0.1)  # the surface 10 cm farther
    assert offsets.tolist() == pytest.approx([-0.1] * 10, abs=1e-4)
    assert torch.isnan(rr_limits.depth_offsets(corr, cloud_to_image, torch.zeros_like(depth))).all()
