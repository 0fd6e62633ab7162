"""Per-pair test results (``pairs.jsonl``), schema 2 of ``metrics.json``, the benchmark record's
``pairs_file`` and ``benchmarks/compare.py``'s paired bootstrap. Fast: step outputs are built by hand."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import pytest
import torch

from dmm_align.geometry import apply_transform, depth_to_points, inverse_transform, make_transform, so3_exp
from dmm_align.metrics import (
    PAIRS_FILE,
    RegistrationMetrics,
    RegistrationMetricsCallback,
    read_metrics_json,
    read_pairs_jsonl,
    write_metrics_json,
    write_pairs_jsonl,
)
from dmm_align.metrics.report import EXTRA_POSE_PAIR_KEYS, PAIR_KEYS
from dmm_align.models.base import HingeOutput
from dmm_align.models.loop import LoopRound
from dmm_align.paths import REPO_ROOT
from dmm_align.types import Correspondences, PairBatch, PatchPairs, PoseEstimate, StepOutput

H, W = 12, 16
K = torch.tensor([[15.0, 0.0, 7.5], [0.0, 15.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
T_GT = make_transform(
    so3_exp(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)), torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
)
WRONG = (0.5, 0.0, 0.0)  # camera-frame offset (m) of a wrong pose: RMSE 0.5 m, far above the 10 cm of RR
COUNT = 20  # correspondences per pair


@dataclass(frozen=True)
class Spec:
    """One pair of a hand-built step: ``outliers`` of its 20 correspondences are 0.5 m off (IR =
    1 - outliers / 20); ``registered`` picks the GT or a wrong protocol pose, ``dpnp`` the same for a "dpnp"
    extra pose (None: no extra pose); ``patches``: its patch pairs' ``is_inlier`` (None: no patch pairs)."""

    scene: str
    pair_id: str
    outliers: int = 0
    registered: bool = True
    dpnp: bool | None = None
    patches: tuple[bool, ...] | None = None


def _pose(registered: bool) -> torch.Tensor:
    """(4, 4) the GT transform, or the GT followed by the wrong camera-frame offset."""
    transform = T_GT.clone()
    if not registered:
        transform[:3, 3] += torch.tensor(WRONG, dtype=torch.float64)
    return transform


def make_step(specs: list[Spec]) -> StepOutput:
    """A step with one pair per spec (a slanted plane at ~2 m); every spec has ``dpnp`` set or none has."""
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                indexing="ij")
    depth = 2.0 + 0.01 * rows + 0.005 * cols  # (H, W)
    cam, pixels = depth_to_points(depth, K)  # (H*W, 3), (H*W, 2)
    cloud = apply_transform(cam, inverse_transform(T_GT))  # (H*W, 3) in the cloud frame
    index = torch.arange(COUNT) * (cloud.shape[0] // COUNT)
    B = len(specs)
    batch = PairBatch(
        image=torch.zeros(B, 1, H, W), depth=depth.expand(B, H, W).clone(), intrinsics=K.expand(B, 3, 3).clone(),
        image_scale=torch.ones(B, 2), points=cloud.repeat(B, 1), lengths=torch.full((B,), cloud.shape[0]),
        cloud_to_image=T_GT.expand(B, 4, 4).clone(), scene=[s.scene for s in specs],
        pair_id=[s.pair_id for s in specs], overlap=torch.ones(B),
    )
    points = []
    for spec in specs:
        moved = cam[index].clone()
        moved[: spec.outliers, 0] += 0.5  # outliers: residual 0.5 m > the 5 cm of IR
        points.append(apply_transform(moved, inverse_transform(T_GT)))
    correspondences = Correspondences(
        pixels[index].repeat(B, 1), torch.cat(points), torch.ones(COUNT * B, dtype=torch.float64),
        torch.arange(B).repeat_interleave(COUNT),
    )
    patch_pairs = None
    if any(s.patches is not None for s in specs):
        flags = [torch.tensor(s.patches or (), dtype=torch.bool) for s in specs]
        batch_index = torch.cat([torch.full((len(f),), b, dtype=torch.long) for b, f in enumerate(flags)])
        zeros = torch.zeros(len(batch_index), dtype=torch.long)
        patch_pairs = PatchPairs(zeros, zeros, batch_index, torch.cat(flags))
    rounds = (LoopRound(0, None, correspondences, HingeOutput(correspondences), None),)
    pose = PoseEstimate(torch.stack([_pose(s.registered) for s in specs]), torch.ones(B, dtype=torch.bool), "ransac")
    extra = {}
    if specs[0].dpnp is not None:
        extra["dpnp"] = PoseEstimate(torch.stack([_pose(bool(s.dpnp)) for s in specs]),
                                     torch.ones(B, dtype=torch.bool), "dpnp")
    return StepOutput(batch, None, None, rounds, patch_pairs, pose, extra_poses=extra)


class FakeModule:
    """What the callback reads of a LightningModule: its device, ``log_dict`` and ``run_config``."""

    def __init__(self, seed: int | None = None) -> None:
        self.device = torch.device("cpu")
        self.run_config = None if seed is None else {"seed": seed}

    def log_dict(self, values: dict[str, float], sync_dist: bool = False, **kwargs: object) -> None:
        pass


def run_test_epoch(write_dir: Path, steps: list[StepOutput], seed: int | None = 7, step: int = 123) -> None:
    """Feeds ``steps`` through a callback's test hooks into ``write_dir``."""
    callback = RegistrationMetricsCallback(write_dir=str(write_dir))
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, global_step=step)
    module = FakeModule(seed)
    for index, output in enumerate(steps):
        callback.on_test_batch_end(trainer, module, output, None, index)
    callback.on_test_epoch_end(trainer, module)


# scene A: 3 pairs, B: 1 pair (so the mean over scenes differs from the mean over pairs)
SPECS = [
    Spec("A", "A/seq/q0", outliers=0, registered=True, dpnp=True, patches=(True, True, False)),
    Spec("A", "A/seq/q1", outliers=10, registered=False, dpnp=True, patches=(False,)),
    Spec("B", "B/seq/q0", outliers=15, registered=True, dpnp=False, patches=()),
    Spec("A", "A/seq/q2", outliers=5, registered=True, dpnp=False, patches=(True,)),
]


def _scene_mean(lines: list[dict[str, Any]], value) -> float:
    """The callback's overall: the unweighted mean over scenes of each scene's mean of ``value(line)``."""
    scenes = sorted({line["scene"] for line in lines})
    means = [sum(value(l) for l in lines if l["scene"] == s) / sum(l["scene"] == s for l in lines) for s in scenes]
    return sum(means) / len(means)


def test_pairs_jsonl_has_one_line_per_pair_with_the_fields(tmp_path: Path) -> None:
    run_test_epoch(tmp_path, [make_step(SPECS[:2]), make_step(SPECS[2:])])
    lines = read_pairs_jsonl(tmp_path / PAIRS_FILE)
    assert len(lines) == len(SPECS) == len((tmp_path / PAIRS_FILE).read_text().splitlines())
    # sorted by (scene, pair_id): the file does not depend on the batch order or how ranks shared the pairs
    assert [l["pair_id"] for l in lines] == ["A/seq/q0", "A/seq/q1", "A/seq/q2", "B/seq/q0"]
    for line in lines:
        assert list(line) == [*PAIR_KEYS, "extra_poses"]
        assert line["seed"] == 7 and line["step"] == 123 and line["pose_source"] == "ransac"
        assert line["correspondences"] == COUNT and set(line["extra_poses"]) == {"dpnp"}
        assert list(line["extra_poses"]["dpnp"]) == list(EXTRA_POSE_PAIR_KEYS)
    by_id = {l["pair_id"]: l for l in lines}
    for spec in SPECS:
        line = by_id[spec.pair_id]
        assert line["scene"] == spec.scene and line["IR"] == pytest.approx(1 - spec.outliers / COUNT)
        assert line["registered"] is spec.registered and line["extra_poses"]["dpnp"]["registered"] is spec.dpnp
        assert line["patch_pairs"] == len(spec.patches)
        expected_pir = sum(spec.patches) / len(spec.patches) if spec.patches else 0.0
        assert line["PIR"] == pytest.approx(expected_pir)
        assert line["RMSE"] == pytest.approx(0.0 if spec.registered else 0.5, abs=1e-9)
        assert line["RTE_m"] == pytest.approx(0.0 if spec.registered else 0.5, abs=1e-9)
        assert line["extra_poses"]["dpnp"]["RMSE"] == pytest.approx(0.0 if spec.dpnp else 0.5, abs=1e-9)

    # consistent with metrics.json: its overall is the mean over scenes of the per-pair values' scene means
    document = read_metrics_json(tmp_path / "metrics.json")
    overall = document["overall"]
    assert overall["IR"] == pytest.approx(_scene_mean(lines, lambda l: l["IR"]))
    assert overall["IR"] != pytest.approx(sum(l["IR"] for l in lines) / len(lines))  # scene-weighted indeed
    assert overall["RR"] == pytest.approx(_scene_mean(lines, lambda l: float(l["registered"])))
    assert overall["PIR"] == pytest.approx(_scene_mean(lines, lambda l: l["PIR"]))
    fmr = document["thresholds"]["fmr_ratio"]
    assert overall["FMR"] == pytest.approx(_scene_mean(lines, lambda l: float(l["IR"] >= fmr)))
    dpnp = document["extra_poses"]["dpnp"]["overall"]["RR"]
    assert dpnp == pytest.approx(_scene_mean(lines, lambda l: float(l["extra_poses"]["dpnp"]["registered"])))
    assert document["num_pairs"] == len(lines)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "metrics.md", PAIRS_FILE]  # no temp


def test_pairs_without_patches_extra_poses_or_seed(tmp_path: Path) -> None:
    run_test_epoch(tmp_path, [make_step([Spec("A", "A/0"), Spec("A", "A/1", registered=False)])], seed=None)
    lines = read_pairs_jsonl(tmp_path / PAIRS_FILE)
    assert [list(l) for l in lines] == [list(PAIR_KEYS)] * 2  # no extra_poses key without further poses
    assert all(l["PIR"] is None and l["patch_pairs"] is None and l["seed"] is None for l in lines)
    assert [l["registered"] for l in lines] == [True, False]


def test_metrics_json_has_the_mean_diagnostics_over_the_pairs_where_defined(tmp_path: Path) -> None:
    nan = torch.tensor(float("nan"))
    steps = [
        replace(make_step(SPECS[:2]), diagnostics={"fine_top1": torch.tensor(0.5), "never": nan}),
        replace(make_step(SPECS[2:3]), diagnostics={"fine_top1": torch.tensor(0.2), "never": nan}),
        replace(make_step(SPECS[3:]), diagnostics={"fine_top1": nan, "never": nan}),
    ]
    run_test_epoch(tmp_path, steps)
    document = read_metrics_json(tmp_path / "metrics.json")
    # batch means weighted by their pairs; the pair where it is undefined is left out
    assert document["diagnostics"]["fine_top1"] == pytest.approx((2 * 0.5 + 0.2) / 3)
    assert document["diagnostics"]["never"] is None
    run_test_epoch(tmp_path / "none", [make_step(SPECS)])
    assert "diagnostics" not in read_metrics_json(tmp_path / "none" / "metrics.json")
    (tmp_path / "bad.json").write_text(json.dumps(document | {"diagnostics": {"fine_top1": "high"}}))
    with pytest.raises(ValueError, match="bad.json: diagnostics"):
        read_metrics_json(tmp_path / "bad.json")


def test_pairs_of_loaded_weights_carry_the_checkpoint_step(tmp_path: Path) -> None:
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, global_step=0)  # an evaluation's
    module = FakeModule(0)
    module.trained_steps = 3000
    callback.on_test_batch_end(trainer, module, make_step(SPECS), None, 0)
    callback.on_test_epoch_end(trainer, module)
    assert {line["step"] for line in read_pairs_jsonl(tmp_path / PAIRS_FILE)} == {3000}


def test_metric_keeps_pair_rows_until_reset() -> None:
    metric = RegistrationMetrics()
    metric.update(make_step(SPECS[:2]))
    metric.update(make_step(SPECS[2:]))
    rows = metric.pair_rows()  # compute() runs when it has not
    assert [r["pair_id"] for r in rows] == [s.pair_id for s in SPECS]  # update order
    assert metric.compute()["num_pairs"] == len(rows)
    metric.reset()
    assert metric.pair_rows() == []


def test_validation_writes_no_pairs(tmp_path: Path) -> None:
    callback = RegistrationMetricsCallback(write_dir=str(tmp_path))
    trainer = SimpleNamespace(sanity_checking=False, is_global_zero=True, global_step=5)
    callback.on_validation_batch_end(trainer, FakeModule(0), make_step(SPECS), None, 0)
    callback.on_validation_epoch_end(trainer, FakeModule(0))
    assert callback.summaries["val"]["num_pairs"] == len(SPECS)
    assert list(tmp_path.iterdir()) == [] and callback.test_pairs == []


def _document(tmp_path: Path) -> dict[str, Any]:
    run_test_epoch(tmp_path, [make_step(SPECS)])
    return json.loads((tmp_path / "metrics.json").read_text())


def test_schema_2_reads_and_schema_1_still_reads(tmp_path: Path) -> None:
    document = _document(tmp_path / "run")
    assert document["schema"] == 2 and document["pairs"] == PAIRS_FILE
    assert list(document)[-2:] == ["pairs", "extra_poses"]
    assert read_metrics_json(tmp_path / "run" / "metrics.json") == document
    # a document without a pairs file (metrics_val.json, an older file) is schema 1, and reads
    old = {key: value for key, value in document.items() if key != "pairs"} | {"schema": 1}
    (tmp_path / "old.json").write_text(json.dumps(old))
    assert read_metrics_json(tmp_path / "old.json")["schema"] == 1
    metric = RegistrationMetrics()
    metric.update(make_step(SPECS))
    plain = read_metrics_json(write_metrics_json(tmp_path / "val.json", metric.compute(), split="val"))
    assert plain["schema"] == 1 and "pairs" not in plain
    named = read_metrics_json(write_metrics_json(tmp_path / "t.json", metric.compute(), split="test", pairs="p.jsonl"))
    assert named["schema"] == 2 and named["pairs"] == "p.jsonl"
    bad = {
        "schema 2 without pairs": {key: v for key, v in document.items() if key != "pairs"},
        "schema 1 with pairs": document | {"schema": 1},
        "schema 3": document | {"schema": 3},
    }
    for name, content in bad.items():
        (tmp_path / "bad.json").write_text(json.dumps(content))
        with pytest.raises(ValueError, match="bad.json"):
            read_metrics_json(tmp_path / "bad.json")


def test_a_bad_pairs_line_names_its_file_and_line(tmp_path: Path) -> None:
    run_test_epoch(tmp_path, [make_step(SPECS)])
    path = tmp_path / PAIRS_FILE
    lines = path.read_text().splitlines()
    for broken, match in (("{not json", "not JSON"), ('{"pair_id": "x"}', "missing scene"), ("[1, 2]", "object")):
        path.write_text("\n".join([lines[0], broken, *lines[1:]]) + "\n")
        with pytest.raises(ValueError, match=rf"pairs\.jsonl:2: .*{match}"):
            read_pairs_jsonl(path)
    with pytest.raises(FileNotFoundError, match="nothing.jsonl"):
        read_pairs_jsonl(tmp_path / "nothing.jsonl")


def _load_script(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` imported as it runs: its folder on ``sys.path``."""
    path = REPO_ROOT / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"{name}_pairs_results", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a dataclass resolves its module's annotations through sys.modules
    sys.path.insert(0, str(path.parent))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(path.parent))
    return module


def test_train_matchers_record_names_the_pairs_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    script = _load_script("train_matchers")
    monkeypatch.setattr(script, "ROOT", tmp_path)  # run folders are recorded relative to the repository
    run_dir = tmp_path / "benchmarks" / "runs" / "synthetic" / "bench_x" / "strict_ds-s0"
    run_test_epoch(run_dir, [make_step(SPECS)])
    metrics = read_metrics_json(run_dir / "metrics.json")

    def record(split: str, document: dict[str, Any]) -> dict[str, Any]:
        return script._record("synthetic", split, "strict_ds", 0, "bench_x", 10, 1.0, "abc1234", run_dir,
                              ["dmm-align", "train"], document)

    test = record("test", metrics)
    assert test["pairs_file"] == PAIRS_FILE and (tmp_path / test["run_dir"] / test["pairs_file"]).is_file()
    val = record("val", {key: value for key, value in metrics.items() if key != "pairs"} | {"schema": 1})
    assert "pairs_file" not in val
    (run_dir / PAIRS_FILE).unlink()
    assert "pairs_file" not in record("test", metrics)  # named but gone: no dangling path in the record


# ------------------------------------------------------------------------------------------ compare.py


@pytest.fixture(scope="module")
def compare() -> ModuleType:
    return _load_script("compare")


def write_run(folder: Path, registered: list[bool], seed: int = 0, pair_ids: list[str] | None = None,
              ir: list[float] | None = None, fmr_ratio: float = 0.1) -> Path:
    """A synthetic run folder: ``pairs.jsonl`` (two scenes, a "dpnp" pose registered where the protocol pose
    is not) and a schema-2 ``metrics.json`` carrying the thresholds."""
    count = len(registered)
    pair_ids = pair_ids or [f"{'AB'[i % 2]}/p{i:03d}" for i in range(count)]
    ir = ir or [0.05 + 0.9 * (i % 7) / 6 for i in range(count)]
    rows = [
        {"pair_id": pid, "scene": pid.split("/")[0], "seed": seed, "step": 10, "IR": ir[i], "PIR": None,
         "correspondences": 20, "patch_pairs": None, "RMSE": 0.01 if registered[i] else 0.5, "RRE_deg": 1.0,
         "RTE_m": 0.01, "registered": registered[i], "pose_source": "ransac",
         "extra_poses": {"dpnp": {"RMSE": 0.0, "RRE_deg": 0.0, "RTE_m": 0.0, "registered": not registered[i]}}}
        for i, pid in enumerate(pair_ids)
    ]
    write_pairs_jsonl(folder / PAIRS_FILE, rows)
    document = {
        "schema": 2, "split": "test", "pose_source": "ransac", "correspondences": None,
        "thresholds": {"preset": None, "inlier_m": 0.05, "fmr_ratio": fmr_ratio, "rmse_m": 0.1, "max_depth_m": 6.0,
                       "mask_invalid_depth": False},
        "overall": {}, "per_scene": {}, "num_pairs": count, "num_failed": 0, "data": None, "pairs": PAIRS_FILE,
    }
    (folder / "metrics.json").write_text(json.dumps(document))
    return folder


def test_identical_runs_differ_by_zero(compare: ModuleType, tmp_path: Path) -> None:
    registered = [i % 3 == 0 for i in range(100)]
    a = compare.load_run(write_run(tmp_path / "a", registered))
    b = compare.load_run(write_run(tmp_path / "b", registered, seed=1))
    for metric in ("RR", "IR", "FMR"):
        result = compare.compare([a], [b], metric=metric, resamples=500)
        assert result["difference"] == 0.0 and result["a"]["mean"] == result["b"]["mean"]
        low, high = result["interval"]
        assert low <= 0.0 <= high and not result["beyond_noise"]
    assert compare.compare([a], [b], resamples=200)["b"]["seeds"] == [1]


def test_forty_more_registered_pairs_of_a_hundred_are_beyond_noise(
    compare: ModuleType, tmp_path: Path
) -> None:
    base = [i % 4 == 0 for i in range(100)]  # 25 registered
    better = [r or (i % 4 != 0 and i < 54) for i, r in enumerate(base)]  # + 40 (pairs 1..53 not divisible by 4)
    assert sum(better) - sum(base) == 40
    # two seeds per preset, which flip a few pairs each
    runs_a = [compare.load_run(write_run(tmp_path / f"a{s}", [r != (i == 90 + s) for i, r in enumerate(base)], s))
              for s in (0, 1)]
    runs_b = [compare.load_run(write_run(tmp_path / f"b{s}", [r != (i == 97 - s) for i, r in enumerate(better)], s))
              for s in (0, 1)]
    result = compare.compare(runs_a, runs_b, metric="RR", resamples=2000, seed=3)
    assert result["difference"] == pytest.approx(0.40, abs=0.02)
    low, high = result["interval"]
    assert 0.0 < low < result["difference"] < high and result["beyond_noise"]
    assert "differs beyond noise" in compare.format_compare(result)
    # the same numbers on the further pose, which registers exactly the other pairs: B - A = -0.40
    dpnp = compare.compare(runs_a, runs_b, metric="RR", pose="dpnp", resamples=500)
    assert dpnp["difference"] == pytest.approx(-result["difference"]) and dpnp["beyond_noise"]
    # the bootstrap is reproducible from its seed
    again = [compare.compare(runs_a, runs_b, resamples=300, seed=5) for _ in range(2)]
    assert again[0] == again[1]


def test_mismatched_pair_ids_are_an_error_naming_them(compare: ModuleType, tmp_path: Path) -> None:
    ids = [f"A/p{i:03d}" for i in range(10)]
    a = compare.load_run(write_run(tmp_path / "a", [True] * 10, pair_ids=ids))
    b = compare.load_run(write_run(tmp_path / "b", [True] * 10, pair_ids=ids[:9] + ["A/extra"]))
    named = r"only in .*b/pairs\.jsonl: A/extra.*only in .*a/pairs\.jsonl: A/p009"
    with pytest.raises(compare.CompareError, match=named):
        compare.compare([a], [b], resamples=10)


def test_compare_command_line(compare: ModuleType, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_run(tmp_path / "a", [i % 2 == 0 for i in range(40)])
    write_run(tmp_path / "b", [True] * 40)
    out = tmp_path / "out" / "result.json"
    code = compare.main([str(tmp_path / "a"), "--vs", str(tmp_path / "b"), "--resamples", "300", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "B - A: +50.0 points" in printed and "differs beyond noise" in printed
    saved = json.loads(out.read_text())
    assert saved["metric"] == "RR" and saved["difference"] == pytest.approx(0.5) and saved["num_scenes"] == 2
    # errors name the file (and the line)
    assert compare.main([str(tmp_path / "a"), "--vs", str(tmp_path / "missing")]) == 2
    assert "missing: no such run folder" in capsys.readouterr().err
    lines = (tmp_path / "b" / PAIRS_FILE).read_text().splitlines()
    (tmp_path / "b" / PAIRS_FILE).write_text("\n".join(lines[:3] + ["{oops"] + lines[3:]) + "\n")
    assert compare.main([str(tmp_path / "a"), "--vs", str(tmp_path / "b")]) == 2
    assert f"{tmp_path / 'b' / PAIRS_FILE}:4: not JSON" in capsys.readouterr().err
    (tmp_path / "b" / PAIRS_FILE).unlink()
    assert compare.main([str(tmp_path / "a"), "--vs", str(tmp_path / "b")]) == 2
    assert "no such pairs file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare.main([str(tmp_path / "a")])  # no --vs


def test_fmr_uses_each_runs_threshold_and_differing_protocols_are_an_error(
    compare: ModuleType, tmp_path: Path
) -> None:
    ir = [0.05, 0.15, 0.3, 0.5] * 5
    a = compare.load_run(write_run(tmp_path / "a", [True] * 20, ir=ir))
    fmr = compare.compare([a], [a], metric="FMR", resamples=50)["a"]["mean"]
    assert fmr == pytest.approx(0.75)  # IR >= 0.1
    strict = compare.load_run(write_run(tmp_path / "strict", [True] * 20, ir=ir, fmr_ratio=0.25))
    with pytest.raises(compare.CompareError, match="thresholds"):
        compare.compare([a], [strict], metric="FMR", resamples=50)


def test_detectable_difference_from_three_seeds(compare: ModuleType, tmp_path: Path) -> None:
    base = [i % 3 == 0 for i in range(60)]
    same = [compare.load_run(write_run(tmp_path / f"same{s}", base, s)) for s in range(3)]
    assert compare.detectable(same, resamples=300)["detectable"] == 0.0  # seeds that agree: no seed noise
    # seeds that disagree on 0, 6 and 12 pairs: a spread of 10 points in RR
    spread = [compare.load_run(write_run(tmp_path / f"s{s}", [r or i < 6 * s for i, r in enumerate(base)], s))
              for s in range(3)]
    result = compare.detectable(spread, resamples=2000)
    low, high = result["null_interval"]
    assert low < 0 < high and 0.0 < result["detectable"] < 0.2
    assert "smallest detectable difference" in compare.format_detectable(result)
    with pytest.raises(compare.CompareError, match="at least 3 seeds"):
        compare.detectable(spread[:2], resamples=10)


def test_compare_reads_callback_written_runs(compare: ModuleType, tmp_path: Path) -> None:
    """End to end: two run folders as the test epoch writes them, compared on both poses."""
    a_specs = [Spec("A", f"A/{i}", registered=i < 2, dpnp=True) for i in range(4)]
    b_specs = [Spec("A", f"A/{i}", registered=True, dpnp=i < 1) for i in range(4)]
    run_test_epoch(tmp_path / "a", [make_step(a_specs)], seed=0)
    run_test_epoch(tmp_path / "b", [make_step(b_specs)], seed=1)
    a, b = compare.load_run(tmp_path / "a"), compare.load_run(tmp_path / "b")
    assert compare.compare([a], [b], resamples=100)["difference"] == pytest.approx(0.5)
    assert compare.compare([a], [b], pose="dpnp", resamples=100)["difference"] == pytest.approx(-0.75)
    assert not math.isnan(compare.compare([a], [b], metric="IR", resamples=100)["interval"][0])
