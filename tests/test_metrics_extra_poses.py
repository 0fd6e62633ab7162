"""Further poses (``StepOutput.extra_poses``) reported beside the protocol pose: the callback's logs and
summaries, ``metrics.json`` / ``metrics.md``, and the benchmark records built from them."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest
import torch

from dmm_align.geometry import apply_transform, depth_to_points, inverse_transform, make_transform, so3_exp
from dmm_align.metrics import RegistrationMetrics, RegistrationMetricsCallback, read_metrics_json, write_metrics_json
from dmm_align.models.base import HingeOutput
from dmm_align.models.loop import LoopRound
from dmm_align.paths import REPO_ROOT
from dmm_align.types import Correspondences, PairBatch, PoseEstimate, StepOutput

H, W = 12, 16
K = torch.tensor([[15.0, 0.0, 7.5], [0.0, 15.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
T_GT = make_transform(
    so3_exp(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)), torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
)
WRONG = (0.5, 0.0, 0.0)  # camera-frame offset (m) of a wrong pose: RMSE 0.5 m, far above the 10 cm of RR


def moved(offset: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> torch.Tensor:
    """(4, 4) the GT transform followed by a camera-frame translation ``offset``."""
    transform = T_GT.clone()
    transform[:3, 3] += torch.tensor(offset, dtype=torch.float64)
    return transform


def make_step(scenes: list[str], dpnp: list[tuple[float, float, float]] | None) -> StepOutput:
    """A step of one exact pair per scene (a slanted plane at ~2 m, 20 exact correspondences each), its
    protocol pose the GT on every sample; ``dpnp`` (one offset per sample) adds an extra "dpnp" pose."""
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                indexing="ij")
    depth = 2.0 + 0.01 * rows + 0.005 * cols  # (H, W)
    cam, pixels = depth_to_points(depth, K)  # (H*W, 3), (H*W, 2)
    cloud = apply_transform(cam, inverse_transform(T_GT))  # (H*W, 3) in the cloud frame
    index = torch.arange(20) * (cloud.shape[0] // 20)
    B = len(scenes)
    batch = PairBatch(
        image=torch.zeros(B, 1, H, W), depth=depth.expand(B, H, W).clone(), intrinsics=K.expand(B, 3, 3).clone(),
        image_scale=torch.ones(B, 2), points=cloud.repeat(B, 1), lengths=torch.full((B,), cloud.shape[0]),
        cloud_to_image=T_GT.expand(B, 4, 4).clone(), scene=list(scenes), pair_id=[f"{s}-0" for s in scenes],
        overlap=torch.ones(B),
    )
    correspondences = Correspondences(
        pixels[index].repeat(B, 1), cloud[index].repeat(B, 1), torch.ones(20 * B, dtype=torch.float64),
        torch.arange(B).repeat_interleave(20),
    )
    rounds = (LoopRound(0, None, correspondences, HingeOutput(correspondences), None),)
    pose = PoseEstimate(T_GT.expand(B, 4, 4).clone(), torch.ones(B, dtype=torch.bool), "ransac")
    step = StepOutput(batch, None, None, rounds, None, pose)
    if dpnp is None:
        return step
    extra = PoseEstimate(torch.stack([moved(offset) for offset in dpnp]), torch.ones(B, dtype=torch.bool), "dpnp")
    return dataclasses.replace(step, extra_poses={"dpnp": extra})


class FakeModule:
    """What the callback reads of a LightningModule: its device and ``log_dict``."""

    def __init__(self) -> None:
        self.device = torch.device("cpu")
        self.logged: dict[str, float] = {}

    def log_dict(self, values: dict[str, float], sync_dist: bool = False, **kwargs: object) -> None:
        self.logged.update(values)


TRAINER = SimpleNamespace(sanity_checking=False, is_global_zero=True)


def run_test_epoch(callback: RegistrationMetricsCallback, steps: list[StepOutput]) -> FakeModule:
    """Feeds ``steps`` through the callback's test hooks and ends the epoch."""
    module = FakeModule()
    for index, step in enumerate(steps):
        callback.on_test_batch_end(TRAINER, module, step, None, index)
    callback.on_test_epoch_end(TRAINER, module)
    return module


def test_extra_pose_reported_beside_the_protocol_pose(tmp_path: Path) -> None:
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    # the protocol pose is right on both pairs, the DPnP pose on A only
    module = run_test_epoch(callback, [make_step(["A", "B"], dpnp=[(0.0, 0.0, 0.0), WRONG])])
    assert module.logged["test/RR"] == pytest.approx(1.0) and module.logged["test/RR_dpnp"] == pytest.approx(0.5)
    assert module.logged["test/RRE_deg_dpnp"] == pytest.approx(0.0, abs=1e-3)
    assert module.logged["test/RTE_m_dpnp"] == pytest.approx(0.0, abs=1e-9)
    assert not {"test/IR_dpnp", "test/FMR_dpnp", "test/PIR_dpnp"} & set(module.logged)  # pose-independent
    assert callback.summary_for("test", "dpnp") is callback.extra_summaries["test"]["dpnp"]
    assert callback.summary_for("test")["overall"]["RR"] == pytest.approx(1.0)
    with pytest.raises(KeyError, match="'hinge'.*have: dpnp"):
        callback.summary_for("test", "hinge")

    document = read_metrics_json(tmp_path / "metrics.json")
    assert document["schema"] == 2 and document["pairs"] == "pairs.jsonl" and document["pose_source"] == "ransac"
    assert document["overall"]["RR"] == pytest.approx(1.0)
    assert list(document)[-1] == "extra_poses" and set(document["extra_poses"]) == {"dpnp"}
    dpnp = document["extra_poses"]["dpnp"]
    assert dpnp["pose_source"] == "dpnp" and set(dpnp["overall"]) == {"RR", "RRE_deg", "RTE_m"}
    assert dpnp["overall"]["RR"] == pytest.approx(0.5)
    assert dpnp["per_scene"]["A"]["RR"] == 1.0 and dpnp["per_scene"]["B"] == {"RR": 0.0, "RRE_deg": None, "RTE_m": None}
    markdown = (tmp_path / "metrics.md").read_text()
    assert "## Further poses" in markdown
    assert "| protocol | ransac | 100.0 |" in markdown and "| dpnp | dpnp | 50.0 |" in markdown


def test_without_extra_poses_metrics_json_is_unchanged(tmp_path: Path) -> None:
    steps = [make_step(["A", "B"], dpnp=None)]
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path / "callback"))
    module = run_test_epoch(callback, steps)
    assert not any(name.endswith("_dpnp") for name in module.logged) and callback.extra_summaries["test"] == {}
    # the file the summary alone gives (with the pairs file the test epoch writes beside it), as before extra
    # poses were reported: byte for byte
    metric = RegistrationMetrics()
    metric.update(steps[0])
    reference = write_metrics_json(tmp_path / "reference.json", metric.compute(), split="test", pose_source="ransac",
                                   pairs="pairs.jsonl")
    written = tmp_path / "callback" / "metrics.json"
    assert written.read_bytes() == reference.read_bytes()
    assert "extra_poses" not in read_metrics_json(written)
    assert "Further poses" not in (tmp_path / "callback" / "metrics.md").read_text()


def test_malformed_extra_poses_do_not_read(tmp_path: Path) -> None:
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    run_test_epoch(callback, [make_step(["A"], dpnp=[WRONG])])
    document = json.loads((tmp_path / "metrics.json").read_text())
    document["extra_poses"]["dpnp"].pop("pose_source")
    (tmp_path / "bad.json").write_text(json.dumps(document))
    with pytest.raises(ValueError, match="extra_poses"):
        read_metrics_json(tmp_path / "bad.json")


def test_extra_pose_missing_after_it_appeared_is_an_error() -> None:
    callback = RegistrationMetricsCallback()
    module = FakeModule()
    callback.on_validation_batch_end(TRAINER, module, make_step(["A"], dpnp=[WRONG]), None, 0)
    with pytest.raises(ValueError, match="no extra pose 'dpnp'"):
        callback.on_validation_batch_end(TRAINER, module, make_step(["B"], dpnp=None), None, 1)
    # a key that appears only after steps without it would also cover fewer pairs than the protocol pose
    late = RegistrationMetricsCallback()
    late.on_validation_batch_end(TRAINER, module, make_step(["A"], dpnp=None), None, 0)
    with pytest.raises(ValueError, match="extra pose 'dpnp' that the 1 earlier"):
        late.on_validation_batch_end(TRAINER, module, make_step(["B"], dpnp=[WRONG]), None, 1)


def test_extra_poses_are_checked_per_epoch() -> None:
    """A new epoch starts afresh: a pose the model stopped returning leaves no stale summary behind."""
    callback = RegistrationMetricsCallback()
    module = FakeModule()
    for dpnp in ([WRONG], None):
        callback.on_validation_batch_end(TRAINER, module, make_step(["A"], dpnp=dpnp), None, 0)
        callback.on_validation_epoch_end(TRAINER, module)
    assert callback.summaries["val"]["num_pairs"] == 1 and callback.extra_summaries["val"] == {}


def _train_matchers() -> ModuleType:
    """``benchmarks/train_matchers.py`` imported as it runs: its folder on ``sys.path``."""
    path = REPO_ROOT / "benchmarks" / "train_matchers.py"
    spec = importlib.util.spec_from_file_location("train_matchers_extra_poses", path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path.parent))
    return module


def test_train_matchers_record_keeps_the_extra_poses(tmp_path: Path) -> None:
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    run_test_epoch(callback, [make_step(["A", "B"], dpnp=[(0.0, 0.0, 0.0), WRONG])])
    metrics = read_metrics_json(tmp_path / "metrics.json")
    script = _train_matchers()
    run_dir = REPO_ROOT / "benchmarks" / "runs" / "synthetic" / "bench_x" / "strict_ds-s0"

    def record(document: dict) -> dict:
        return script._record("synthetic", "test", "strict_ds", 0, "bench_x", 10, 1.0, "abc1234", run_dir,
                              ["dmm-align", "train"], document)

    with_extras = record(metrics)
    assert with_extras["RR"] == pytest.approx(1.0)
    assert set(with_extras["extra_poses"]) == {"dpnp"}
    assert with_extras["extra_poses"]["dpnp"]["RR"] == pytest.approx(0.5)
    assert set(with_extras["extra_poses"]["dpnp"]) == {"RR", "RRE_deg", "RTE_m"}
    without = {key: value for key, value in metrics.items() if key != "extra_poses"}
    plain = record(without)
    assert "extra_poses" not in plain
    assert {k: v for k, v in with_extras.items() if k != "extra_poses"} == plain
