"""Pairs built from the real 7-Scenes redkitchen sample (../shared/data) agree with the query depth under
the ground-truth pose and disagree under a perturbed one."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dmm_align.data.index import PairRecord
from dmm_align.data.pairs import PairParams
from dmm_align.data.prepare import prepare_pairs
from dmm_align.data.sevenscenes_official import SevenScenesDataset
from dmm_align.paths import REPO_ROOT

SAMPLE = (REPO_ROOT / "../shared/data/7scenes-redkitchen").resolve()

pytestmark = [
    pytest.mark.shared_data,
    pytest.mark.skipif(not SAMPLE.is_dir(), reason=f"shared redkitchen sample not found at {SAMPLE}"),
]


def depth_residual(cloud: np.ndarray, cloud_to_image: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray) -> float:
    """Median |z_projected - depth| (metres) over the cloud points that land on valid query pixels."""
    cam = cloud.astype(np.float64) @ cloud_to_image[:3, :3].T + cloud_to_image[:3, 3]
    cam = cam[cam[:, 2] > 0.1]
    u = np.round(intrinsics[0, 0] * cam[:, 0] / cam[:, 2] + intrinsics[0, 2]).astype(int)
    v = np.round(intrinsics[1, 1] * cam[:, 1] / cam[:, 2] + intrinsics[1, 2]).astype(int)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    observed = depth[v[inside], u[inside]]
    valid = observed > 0
    assert valid.sum() > 1000, "too few fragment points land on the query"
    return float(np.median(np.abs(cam[inside, 2][valid] - observed[valid])))


@pytest.fixture(scope="module")
def records(tmp_path_factory: pytest.TempPathFactory) -> list[PairRecord]:
    out = tmp_path_factory.mktemp("redkitchen-pairs")
    report = prepare_pairs(
        "7scenes", SevenScenesDataset(), SAMPLE, out, PairParams(fragment_frames=5),
        {"test": ["redkitchen:0-19"]}, pose_tolerance=1e-3, progress=False,
    )
    return report.index.records("test")


def test_sample_pairs(records: list[PairRecord]) -> None:
    assert len(records) >= 6
    assert all(r.overlap >= 0.5 for r in records)
    assert {r.fragment_frames for r in records} <= {(0, 4), (5, 9), (10, 14), (15, 19)}
    np.testing.assert_allclose(records[0].intrinsics, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])


def test_ground_truth_projects_onto_query_depth(records: list[PairRecord]) -> None:
    perturbation = np.eye(4)
    perturbation[:3, :3] = Rotation.from_rotvec(np.deg2rad(5.0) * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)).as_matrix()
    perturbation[:3, 3] = np.full(3, 0.1 / np.sqrt(3))  # 10 cm
    for record in records:
        cloud = np.load(record.cloud_file)
        depth = cv2.imread(str(record.depth_file), cv2.IMREAD_ANYDEPTH).astype(np.float64) / record.depth_scale
        assert depth_residual(cloud, record.cloud_to_image, depth, record.intrinsics) < 0.03, record.pair_id
        assert depth_residual(cloud, perturbation @ record.cloud_to_image, depth, record.intrinsics) > 0.08, record.pair_id
