"""Registration metrics (2D3D-MATR protocol), their summary, reports and the Lightning callback."""

from __future__ import annotations

import dataclasses

import json
import math
from dataclasses import dataclass
from types import SimpleNamespace

import pytest
import torch

from dmm_align.geometry import apply_transform, depth_to_points, inverse_transform, make_transform, so3_exp
from dmm_align.metrics import (
    METRIC_NAMES,
    THRESHOLD_PRESETS,
    RegistrationMetrics,
    RegistrationMetricsCallback,
    Thresholds,
    correspondence_residuals,
    evaluate_pair,
    get_thresholds,
    inlier_ratio,
    markdown_table,
    patch_inlier_ratio,
    read_metrics_json,
    registration_rmse,
    rich_table,
    scene_id,
    write_metrics_json,
)
from dmm_align.models.base import HingeOutput
from dmm_align.models.loop import LoopRound
from dmm_align.types import Correspondences, PairBatch, PatchPairs, PoseEstimate, StepOutput

H, W = 24, 32
K = torch.tensor([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
T_GT = make_transform(
    so3_exp(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)),
    torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64),
)
MATR = THRESHOLD_PRESETS["matr"]


def translated(transform: torch.Tensor, offset: tuple[float, float, float]) -> torch.Tensor:
    """``transform`` followed by a camera-frame translation."""
    moved = transform.clone()
    moved[:3, 3] += torch.tensor(offset, dtype=transform.dtype)
    return moved


@dataclass
class Pair:
    scene: str
    depth: torch.Tensor  # (H, W)
    cloud: torch.Tensor  # (N, 3) cloud frame
    transform: torch.Tensor  # (4, 4) GT
    pixels: torch.Tensor  # (K, 2)
    points: torch.Tensor  # (K, 3) cloud frame
    estimate: torch.Tensor | None
    is_inlier: torch.Tensor | None = None
    pair_id: str = ""

    @property
    def correspondences(self) -> Correspondences:
        count = self.pixels.shape[0]
        weights = torch.ones(count, dtype=torch.float64)
        return Correspondences(self.pixels, self.points, weights, torch.zeros(count, dtype=torch.long))


def make_pair(
    scene: str = "A",
    transform: torch.Tensor = T_GT,
    count: int = 40,
    point_offset: float = 0.0,
    offset_fraction: float = 1.0,
    estimate: str | tuple[float, float, float] | None = "gt",
    is_inlier: list[bool] | None = None,
) -> Pair:
    """A fronto-parallel-ish surface at ~2 m; correspondences are exact pixel/point pairs, a fraction of
    whose points are moved by ``point_offset`` metres (camera-frame x)."""
    rows, cols = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    depth = 2.0 + 0.01 * rows + 0.005 * cols
    cam, pixels = depth_to_points(depth, K)
    cloud = apply_transform(cam, inverse_transform(transform))
    step = pixels.shape[0] // count
    index = torch.arange(count) * step
    cam_corr = cam[index].clone()
    moved = int(round(offset_fraction * count))
    cam_corr[:moved, 0] += point_offset
    points = apply_transform(cam_corr, inverse_transform(transform))
    if estimate == "gt":
        pose = transform.clone()
    elif estimate is None:
        pose = None
    else:
        pose = translated(transform, estimate)
    flags = None if is_inlier is None else torch.tensor(is_inlier)
    return Pair(scene, depth, cloud, transform, pixels[index], points, pose, flags)


def make_step(pairs: list[Pair]) -> StepOutput:
    B = len(pairs)
    batch = PairBatch(
        image=torch.zeros(B, 1, H, W),
        depth=torch.stack([p.depth for p in pairs]),
        intrinsics=K.expand(B, 3, 3).clone(),
        image_scale=torch.ones(B, 2),
        points=torch.cat([p.cloud for p in pairs]),
        lengths=torch.tensor([p.cloud.shape[0] for p in pairs]),
        cloud_to_image=torch.stack([p.transform for p in pairs]),
        scene=[p.scene for p in pairs],
        pair_id=[p.pair_id or f"{p.scene}-{i}" for i, p in enumerate(pairs)],
        overlap=torch.ones(B),
    )
    parts = []
    for b, p in enumerate(pairs):
        corr = p.correspondences
        index = torch.full_like(corr.batch_index, b)
        parts.append(Correspondences(corr.pixels, corr.points, corr.weights, index))
    patch_pairs = None
    if any(p.is_inlier is not None for p in pairs):
        flags = [p.is_inlier if p.is_inlier is not None else torch.zeros(0, dtype=torch.bool) for p in pairs]
        batch_index = torch.cat([torch.full((len(f),), b) for b, f in enumerate(flags)])
        zeros = torch.zeros(len(batch_index), dtype=torch.long)
        patch_pairs = PatchPairs(zeros, zeros, batch_index, torch.cat(flags))
    success = torch.tensor([p.estimate is not None for p in pairs])
    eye = torch.eye(4, dtype=torch.float64)
    transforms = torch.stack([p.estimate if p.estimate is not None else eye for p in pairs])
    pose = PoseEstimate(transforms, success, "ransac")
    correspondences = Correspondences.cat(parts)
    rounds = (LoopRound(0, None, correspondences, HingeOutput(correspondences), None),)
    return StepOutput(batch, None, None, rounds, patch_pairs, pose)


def evaluate(pair: Pair, thresholds: Thresholds = MATR, mask_invalid: bool = False):
    return evaluate_pair(
        pair.correspondences, pair.depth, K, pair.transform, pair.cloud, pair.estimate, thresholds,
        patch_is_inlier=pair.is_inlier, mask_invalid=mask_invalid, scene=pair.scene,
    )


# ------------------------------------------------------------------------------------------- per pair


def test_perfect_pair():
    pair = make_pair()
    residual, valid = correspondence_residuals(pair.correspondences, pair.depth, K, pair.transform)
    assert residual.shape == (40,) and valid.all()
    assert float(residual.max()) < 1e-9
    metrics = evaluate(pair)
    assert metrics.ir == 1.0 and metrics.fmr_hit and metrics.rr_hit and metrics.pose_success
    assert metrics.rmse == pytest.approx(0.0, abs=1e-9)
    assert metrics.rre_deg == pytest.approx(0.0, abs=1e-3) and metrics.rte_m == pytest.approx(0.0, abs=1e-9)
    assert metrics.pir is None and metrics.num_correspondences == 40 and metrics.scene == "A"


def test_half_shifted_by_10cm():
    pair = make_pair(point_offset=0.10, offset_fraction=0.5)
    residual, _ = correspondence_residuals(pair.correspondences, pair.depth, K, pair.transform)
    torch.testing.assert_close(residual[:20], torch.full((20,), 0.10, dtype=torch.float64))
    metrics = evaluate(pair)
    assert metrics.ir == pytest.approx(0.5) and metrics.fmr_hit


def test_low_ir_misses_fmr():
    metrics = evaluate(make_pair(point_offset=0.2, offset_fraction=0.95))
    assert metrics.ir == pytest.approx(0.05) and not metrics.fmr_hit


def test_invalid_depth_outlier_by_default_excluded_when_masked():
    pair = make_pair()
    pixels = pair.pixels.long()
    pair.depth[pixels[:8, 1], pixels[:8, 0]] = 0.0  # no depth
    pair.depth[pixels[8:10, 1], pixels[8:10, 0]] = 7.0  # over the 6 m cut
    residual, valid = correspondence_residuals(pair.correspondences, pair.depth, K, pair.transform)
    assert valid.sum() == 30 and torch.isinf(residual[~valid]).all()
    assert inlier_ratio(residual, valid, 0.05) == pytest.approx(30 / 40)
    assert inlier_ratio(residual, valid, 0.05, mask_invalid=True) == pytest.approx(1.0)
    assert evaluate(pair).ir == pytest.approx(0.75)
    assert evaluate(pair, mask_invalid=True).ir == pytest.approx(1.0)
    _, valid_far = correspondence_residuals(
        pair.correspondences, pair.depth, K, pair.transform, max_depth=8.0
    )
    assert valid_far.sum() == 32


def test_pixels_outside_image_are_invalid():
    pair = make_pair(count=4)
    pixels = torch.tensor([[-3.0, 2.0], [W + 2.0, 1.0], [1.0, H + 0.0], [2.0, 2.0]], dtype=torch.float64)
    weights = torch.ones(4, dtype=torch.float64)
    corr = Correspondences(pixels, pair.points, weights, torch.zeros(4, dtype=torch.long))
    _, valid = correspondence_residuals(corr, pair.depth, K, pair.transform)
    assert valid.tolist() == [False, False, False, True]


def test_no_correspondences_is_ir_zero():
    empty = torch.zeros(0, dtype=torch.float64)
    assert inlier_ratio(empty, empty.bool(), 0.05) == 0.0
    assert inlier_ratio(torch.ones(3), torch.zeros(3, dtype=torch.bool), 0.05, mask_invalid=True) == 0.0
    pair = make_pair()
    empty_corr = Correspondences.empty(dtype=torch.float64)
    metrics = evaluate_pair(empty_corr, pair.depth, K, pair.transform, pair.cloud, pair.estimate)
    assert metrics.ir == 0.0 and not metrics.fmr_hit and metrics.num_correspondences == 0 and metrics.rr_hit


def test_registration_recall():
    pair = make_pair()
    assert registration_rmse(pair.cloud, pair.transform, pair.transform) == pytest.approx(0.0, abs=1e-12)
    off = translated(pair.transform, (0.2, 0.0, 0.0))
    assert registration_rmse(pair.cloud, off, pair.transform) == pytest.approx(0.2)
    metrics = evaluate(make_pair(estimate=(0.2, 0.0, 0.0)))
    assert metrics.rmse == pytest.approx(0.2) and not metrics.rr_hit and metrics.ir == 1.0
    assert metrics.rte_m == pytest.approx(0.2)
    assert evaluate(make_pair(estimate=(0.0, 0.09, 0.0))).rr_hit


def test_rmse_of_rotation_error():
    pair = make_pair()
    spin = so3_exp(torch.tensor([0.0, 0.0, 0.05], dtype=torch.float64))
    rotated = make_transform(spin, torch.zeros(3, dtype=torch.float64)) @ pair.transform
    cam = apply_transform(pair.cloud, pair.transform)
    expected = math.sqrt(float((2 * (1 - math.cos(0.05))) * (cam[:, :2] ** 2).sum(-1).mean()))
    assert registration_rmse(pair.cloud, rotated, pair.transform) == pytest.approx(expected, rel=1e-6)
    rre = evaluate(Pair(**{**pair.__dict__, "estimate": rotated})).rre_deg
    assert rre == pytest.approx(math.degrees(0.05), rel=1e-6)


def test_failed_pose_is_identity_and_never_registered():
    pair = make_pair(transform=torch.eye(4, dtype=torch.float64), estimate=None)
    assert registration_rmse(pair.cloud, None, pair.transform) == pytest.approx(0.0)
    metrics = evaluate(pair)
    assert not metrics.pose_success and not metrics.rr_hit and metrics.rmse == pytest.approx(0.0)
    far = evaluate(make_pair(estimate=None))
    assert not far.rr_hit and far.rmse > 0.1 and far.rte_m == pytest.approx(float(T_GT[:3, 3].norm()))


def test_diff2i2p_preset_changes_results():
    pair = make_pair(point_offset=0.035, estimate=(0.0, 0.0, 0.05))
    matr = evaluate(pair, THRESHOLD_PRESETS["matr"])
    diff = evaluate(pair, THRESHOLD_PRESETS["diff2i2p"])
    assert (matr.ir, matr.fmr_hit, matr.rr_hit) == (1.0, True, True)
    assert (diff.ir, diff.fmr_hit, diff.rr_hit) == (0.0, False, False)
    assert THRESHOLD_PRESETS["diff2i2p"] == Thresholds(0.025, 0.25, 0.03)
    assert MATR == Thresholds(0.05, 0.1, 0.1)


def test_thresholds_resolution():
    assert get_thresholds("diff2i2p") is THRESHOLD_PRESETS["diff2i2p"]
    assert get_thresholds({"inlier_m": 0.1, "fmr_ratio": 0.2, "rmse_m": 0.3}) == Thresholds(0.1, 0.2, 0.3)
    with pytest.raises(KeyError, match="diff2i2p, matr"):
        get_thresholds("nope")


def test_patch_inlier_ratio():
    assert patch_inlier_ratio(None, 0) is None
    index = torch.tensor([0, 0, 0, 0, 1, 1])
    assert patch_inlier_ratio(PatchPairs(index, index, index), 0) is None
    pairs = PatchPairs(index, index, index, torch.tensor([True, False, True, True, False, False]))
    assert patch_inlier_ratio(pairs, 0) == pytest.approx(0.75)
    assert patch_inlier_ratio(pairs, 1) == 0.0
    assert patch_inlier_ratio(pairs, 2) == 0.0  # patches exist but none predicted for this pair
    assert evaluate(make_pair(is_inlier=[True, False, True, True])).pir == pytest.approx(0.75)


# ------------------------------------------------------------------------------------ epoch summary


def four_pairs(is_inlier: bool = False) -> list[Pair]:
    flags = (lambda f: f) if is_inlier else (lambda f: None)
    return [
        make_pair("A", is_inlier=flags([True, True, False, False])),  # IR 1, RR 1
        make_pair("A", estimate=(0.0, 0.0, 0.05), is_inlier=flags([True])),  # IR 1, RR 1, RTE 5 cm
        make_pair(
            "A", point_offset=0.1, offset_fraction=0.5, estimate=(0.3, 0.0, 0.0), is_inlier=flags([False])
        ),  # IR 0.5, RR 0
        make_pair(
            "B", point_offset=0.1, offset_fraction=0.5, estimate=None, is_inlier=flags([True] * 3 + [False])
        ),  # IR 0.5, pose failure
    ]


def test_summary_per_scene_then_unweighted_mean():
    metric = RegistrationMetrics("matr")
    pairs = four_pairs()
    metric.update(make_step(pairs[:2]))
    metric.update(make_step(pairs[2:]))
    summary = metric.compute()
    assert list(summary["per_scene"]) == ["A", "B"]
    a, b = summary["per_scene"]["A"], summary["per_scene"]["B"]
    assert a["num_pairs"] == 3 and b["num_pairs"] == 1
    assert a["RR"] == pytest.approx(2 / 3) and b["RR"] == 0.0
    assert summary["overall"]["RR"] == pytest.approx(1 / 3)  # not the pair mean 0.5
    assert a["IR"] == pytest.approx((1 + 1 + 0.5) / 3) and b["IR"] == pytest.approx(0.5)
    assert summary["overall"]["IR"] == pytest.approx(((1 + 1 + 0.5) / 3 + 0.5) / 2)
    assert summary["overall"]["FMR"] == pytest.approx(1.0)
    # RRE / RTE: means over registered pairs only; B has none.
    assert a["RTE_m"] == pytest.approx(0.025) and a["RRE_deg"] == pytest.approx(0.0, abs=1e-3)
    assert b["RTE_m"] is None and b["RRE_deg"] is None
    assert summary["overall"]["RTE_m"] == pytest.approx(0.025)
    assert summary["overall"]["PIR"] is None and a["PIR"] is None
    assert summary["num_pairs"] == 4 and summary["num_failed"] == 1
    assert summary["thresholds"]["preset"] == "matr" and summary["thresholds"]["inlier_m"] == 0.05
    assert summary["pose_source"] == "ransac"
    assert set(summary["overall"]) == set(METRIC_NAMES)
    assert metric.scene_names[scene_id("A")] == "A"


def test_summary_pir_with_patches():
    metric = RegistrationMetrics()
    metric.update(make_step(four_pairs(is_inlier=True)))
    summary = metric.compute()
    assert summary["per_scene"]["A"]["PIR"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert summary["per_scene"]["B"]["PIR"] == pytest.approx(0.75)
    assert summary["overall"]["PIR"] == pytest.approx((0.5 + 0.75) / 2)  # the pair mean would be 0.5625


def test_summary_reset_mask_and_pose_key():
    pair = make_pair()
    pixels = pair.pixels.long()
    pair.depth[pixels[:10, 1], pixels[:10, 0]] = 0.0
    default, masked = RegistrationMetrics(), RegistrationMetrics(mask_invalid_depth=True)
    default.update(make_step([pair]))
    masked.update(make_step([pair]))
    assert default.compute()["overall"]["IR"] == pytest.approx(0.75)
    assert masked.compute()["overall"]["IR"] == pytest.approx(1.0)
    default.reset()
    assert default.update_count == 0
    step = make_step([make_pair()])
    bad = PoseEstimate(translated(T_GT, (0.5, 0, 0))[None], torch.tensor([True]), "dpnp")
    step = dataclasses.replace(step, extra_poses={"dpnp": bad})
    hinge = RegistrationMetrics(pose_key="dpnp")
    hinge.update(step)
    assert hinge.compute()["overall"]["RR"] == 0.0 and hinge.compute()["pose_source"] == "dpnp"
    default.update(step)
    assert default.compute()["overall"]["RR"] == 1.0


# ------------------------------------------------------------------------------------------- reports


def test_metrics_json_round_trip(tmp_path):
    metric = RegistrationMetrics()
    metric.update(make_step(four_pairs()))
    summary = metric.compute()
    path = write_metrics_json(tmp_path / "out" / "metrics.json", summary, split="test", pose_source="ransac")
    assert [p.name for p in path.parent.iterdir()] == ["metrics.json"]  # no temporary file left
    document = read_metrics_json(path)
    keys = ["schema", "split", "pose_source", "correspondences", "thresholds", "overall", "per_scene", "num_pairs",
            "num_failed", "data"]
    assert list(document) == keys
    assert document["schema"] == 1 and document["split"] == "test" and document["pose_source"] == "ransac"
    assert document["correspondences"] == "round 0, after the hinge"
    assert document["overall"]["PIR"] is None and document["per_scene"]["B"]["RTE_m"] is None
    assert document["overall"]["RR"] == pytest.approx(1 / 3)
    assert document["per_scene"]["A"]["num_pairs"] == 3
    assert document["num_pairs"] == 4 and document["num_failed"] == 1
    assert set(document["per_scene"]["A"]) == {*METRIC_NAMES, "num_pairs"}
    assert document["thresholds"]["rmse_m"] == 0.1 and document["thresholds"]["mask_invalid_depth"] is False
    assert "NaN" not in path.read_text()
    # A document re-renders the same table as the summary.
    assert markdown_table(document) == markdown_table(summary)
    (tmp_path / "bad.json").write_text(json.dumps({"schema": 2}))
    with pytest.raises(ValueError):
        read_metrics_json(tmp_path / "bad.json")


def test_markdown_and_rich_tables():
    metric = RegistrationMetrics()
    metric.update(make_step(four_pairs(is_inlier=True)))
    text = markdown_table(metric.compute())
    lines = text.strip().splitlines()
    assert lines[0].startswith("| Scene | IR (%) | FMR (%) | RR (%) | PIR (%)")
    assert [line.split("|")[1].strip() for line in lines[2:]] == ["A", "B", "Mean"]
    mean = [cell.strip() for cell in lines[-1].split("|")[1:-1]]
    assert mean[:5] == ["Mean", "66.7", "100.0", "33.3", "62.5"]
    assert lines[3].split("|")[6].strip() == "-"  # B has no registered pair: RRE undefined

    from rich.console import Console

    console = Console(width=120, record=True)
    console.print(rich_table(metric.compute()))
    rendered = console.export_text()
    assert "Mean" in rendered and "33.3" in rendered


# ------------------------------------------------------------------------------------------ callback


class FakeModule:
    def __init__(self) -> None:
        self.device = torch.device("cpu")
        self.logged: dict[str, float] = {}

    def log_dict(self, values, sync_dist=False, **kwargs):
        assert sync_dist
        self.logged.update(values)


def test_callback_hooks_directly(tmp_path):
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True)
    module = FakeModule()
    pairs = four_pairs()
    for stage in ("validation", "test"):
        hook = getattr(callback, f"on_{stage}_batch_end")
        hook(trainer, module, make_step(pairs[:2]), None, 0)
        hook(trainer, module, make_step(pairs[2:]), None, 1)
        getattr(callback, f"on_{stage}_epoch_end")(trainer, module)
    assert module.logged["val/RR"] == pytest.approx(1 / 3)
    assert module.logged["test/RR"] == pytest.approx(1 / 3)
    assert {"val/IR", "val/FMR", "val/RRE_deg", "val/RTE_m"} <= set(module.logged)
    assert "val/PIR" not in module.logged
    assert callback.summary_for("test")["num_failed"] == 1 and callback.summaries["val"]["num_pairs"] == 4
    assert read_metrics_json(tmp_path / "metrics.json")["pose_source"] == "ransac"
    assert "| Mean |" in (tmp_path / "metrics.md").read_text()
    # An epoch without steps logs nothing and keeps the last summary.
    module.logged.clear()
    callback.on_validation_epoch_end(trainer, module)
    assert module.logged == {} and callback.summaries["val"]["num_pairs"] == 4
    with pytest.raises(TypeError, match="StepOutput"):
        callback.on_validation_batch_end(trainer, module, {"loss": 0}, None, 0)
    with pytest.raises(KeyError, match="sanity_check"):
        callback.summary_for("sanity_check")


def test_callback_sanity_check_and_presets():
    with pytest.raises(KeyError, match="diff2i2p, matr"):
        RegistrationMetricsCallback(thresholds="unknown")
    callback = RegistrationMetricsCallback(thresholds="diff2i2p", mask_invalid_depth=True)
    trainer = SimpleNamespace(sanity_checking=True, is_global_zero=True)
    module = FakeModule()
    callback.on_validation_batch_end(trainer, module, make_step([make_pair(point_offset=0.035)]), None, 0)
    callback.on_validation_epoch_end(trainer, module)
    summary = callback.summary_for("sanity_check")
    assert "val" not in callback.summaries
    assert summary["overall"]["IR"] == 0.0 and summary["thresholds"]["preset"] == "diff2i2p"
    assert summary["thresholds"]["mask_invalid_depth"] is True


# lightning 2.6 + torch 2.13: CombinedLoader touches torch's deprecated pytree LeafSpec.
@pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")
def test_callback_in_a_real_trainer(tmp_path):
    import lightning as L

    steps = [make_step(four_pairs()[:2]), make_step(four_pairs()[2:])]

    class Module(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.layer = torch.nn.Linear(1, 1)

        def validation_step(self, batch, batch_idx):
            return steps[batch_idx]

        def test_step(self, batch, batch_idx):
            return steps[batch_idx]

    loader = torch.utils.data.DataLoader(list(range(2)), batch_size=None)
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[callback],
        default_root_dir=str(tmp_path),
    )
    (val,) = trainer.validate(Module(), loader, verbose=False)
    (test,) = trainer.test(Module(), loader, verbose=False)
    assert val["val/RR"] == pytest.approx(1 / 3) and test["test/RR"] == pytest.approx(1 / 3)
    assert callback.summary_for("test")["num_pairs"] == 4
    assert read_metrics_json(tmp_path / "metrics.json")["overall"]["RR"] == pytest.approx(1 / 3)
