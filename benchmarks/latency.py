"""Per-stage inference latency, peak memory and parameter counts of ``matr_baseline``, and fine-stage scaling.

    python benchmarks/latency.py                       # both scales, then the scaling test
    python benchmarks/latency.py --scales cpu --repeats 5 --threads 2
    python benchmarks/latency.py --scales --scaling-points 10000 30000   # scaling test only

A benchmark, not a test: it measures on this machine and writes ``<out>/latency.json`` (every run) and
``<out>/latency.md`` (medians). Weights are random (seed 0): latency does not depend on them, except the
RANSAC pose, which is also timed on synthetic correspondences of a realistic count (see ``--pose-*``).

Input: a synthetic pair built here (no dataset): a room (back wall, floor, two boxes, a tilted panel) seen
by a 480x640 camera with intrinsics 585/320/240; the depth map and a textured grayscale image are
ray-cast from it, and the cloud is sampled on its surfaces (cloud frame = camera frame, 3 mm noise). The
pair carries its query depth and GT pose, as an evaluation batch does.

Stages are read from the model's own profiler ranges, with no copy of the step's order here: each run is
one inference step, ``model.model_step(batch, "test")`` under ``torch.no_grad`` and
``torch.profiler.profile(activities=[ProfilerActivity.CPU])``, and each stage's time is the CPU time of
its ``dmm.<stage>`` ranges (:mod:`dmm_align.profiling`; summed when a stage runs more than once, e.g.
one ``dmm.extract`` per round of the loop). Nested names keep their full name (``dmm.encode.image``,
``dmm.encode.points``); ``other`` is the step's time outside every range. The profiler records every op,
which adds a few percent. Because the pair carries ground truth, ``dmm.coarse`` includes the patch
overlaps and ``dmm.fine`` the per-pair GT assignment (losses / PIR), as in ``dmm-align eval``.

Besides the ranges, two parts are timed alone on the step's own inputs (not in the total): the point
encoder's radius-search pyramid (``point_backbone.build_pyramid``) and the fine formulation on the step's
patch-pair scores (``model.fine.formulation`` on the fine stage's ``LocalAssignment.scores`` and masks).
The pose solver (RANSAC P3P, at most 50000 iterations) is also called alone on 2000 synthetic
correspondences with 50% inliers (in the total, in place of ``dmm.pose``) and 10% inliers; ``dmm.pose``
is the solver on the model's own correspondences (none with random weights).

Each scale runs in a fresh subprocess, so its peak resident memory (``VmHWM``) is its own. The scaling test
(also its own subprocess) grows the cloud at a fixed point density by adding rooms that the camera does not
see, so nodes, and with a fixed number of patch pairs per node the candidate pairs, grow with the points
while the image, patch size and patch points stay fixed; it reports time against points and the log-log
slope of a least-squares fit (target <= 1.2). The ``pairs_per_node`` rule is a second model built here
whose coarse stage (a :class:`CoarseMatching` subclass with the model's coarse weights) pairs every usable
node with its ``topk`` most similar patches; the other stages are the model's own. The test is then rerun
with glibc's mmap for large blocks off (:data:`NO_MMAP`), which separates the cost of page-faulting fresh
large temporaries at every call from the algorithm's own growth.

Use ``--threads 1`` when other jobs share the cores: oversubscribed OpenMP threads make the many small ops
of the Sinkhorn loops several times slower, and the numbers noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, machine_info, markdown_table, require_committed_code, write_json,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = RESULTS
ORIGINAL_HW = (480, 640)
FOCAL, CX, CY = 585.0, 320.0, 240.0
ROOM_POINTS = 10_000
"""Points per room in the scaling test: 10k, 30k, 100k points are 1, 3, 10 rooms at one density."""
SLOPE_TARGET = 1.2
NO_MMAP = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(2**40)}
"""glibc settings of the allocator check: blocks over 32 MiB come from the heap and are reused, instead of
a fresh mmap (page faults and zeroing) at every call."""
FORMULATION_PRESETS = {
    "mutual_topk": "matr_baseline",
    "strict_ds": "strict_ds",
    "partial_ds": "partial_ds",
    "partial_ds_dustbin": "partial_ds_dustbin",
}
STAGE_PREFIX = "dmm."
"""The prefix of the step's profiler ranges (:data:`dmm_align.profiling.STAGE_PREFIX`)."""
STEP_STAGES = tuple(
    STAGE_PREFIX + name
    for name in ("encode.image", "encode.points", "coarse", "fine", "extract", "hinge", "geometry", "refine",
                 "teacher", "pose", "losses")
)
"""The stage ranges of ``RegistrationModule.model_step``, in step order; a range the profile lacks is 0."""
STAGE_LABELS = {
    "dmm.encode.image": "image encoder (`dmm.encode.image`)",
    "dmm.encode.points": "point encoder (`dmm.encode.points`)",
    "pyramid": "  radius-search pyramid, timed alone",
    "dmm.coarse": "coarse: patches, attention, selection, patch GT (`dmm.coarse`)",
    "dmm.fine": "fine: gathers, scores, formulation, per-pair GT, top-k (`dmm.fine`)",
    "formulation": "  fine formulation alone on the step's scores",
    "dmm.extract": "extraction (`dmm.extract`)",
    "dmm.hinge": "hinge (`dmm.hinge`)",
    "dmm.geometry": "geometry (`dmm.geometry`)",
    "dmm.refine": "refinement (`dmm.refine`)",
    "dmm.teacher": "teacher (`dmm.teacher`)",
    "dmm.losses": "loss sum (`dmm.losses`)",
    "other": "step outside the stage ranges",
    "pose": "pose: RANSAC P3P on synthetic correspondences",
    "total": "total (rows above, less those timed alone)",
    "dmm.pose": "pose: RANSAC P3P on the model's correspondences (`dmm.pose`)",
    "step": "whole `model_step` under the profiler",
}
TOTAL_EXCLUDES = ("dmm.pose",)
"""Stage ranges not in the total: the model's own pose is replaced by the solver on synthetic ones."""


def _log(message: str, end: str = "\n") -> None:
    print(message, end=end, flush=True)


def _log(message: str, end: str = "\n") -> None:
    print(message, end=end, flush=True)


# ----------------------------------------------------------------------------------------------------------
# synthetic scene


@dataclass(frozen=True)
class Rect:
    """A planar parallelogram ``origin + a * u + b * v`` for a, b in [0, 1], with a surface shade."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    albedo: float

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def area(self) -> float:
        return float(np.linalg.norm(np.cross(self.u, self.v)))


def _rect(origin: tuple[float, ...], u: tuple[float, ...], v: tuple[float, ...], albedo: float) -> Rect:
    return Rect(np.array(origin, float), np.array(u, float), np.array(v, float), albedo)


def _box(low: tuple[float, float, float], size: tuple[float, float, float], albedo: float) -> list[Rect]:
    """The five faces of an axis-aligned box standing on the floor (camera frame, y down: no bottom face)."""
    (x, y, z), (sx, sy, sz) = low, size
    return [
        _rect((x, y, z), (sx, 0, 0), (0, sy, 0), albedo),  # front
        _rect((x, y, z + sz), (sx, 0, 0), (0, sy, 0), albedo * 0.9),  # back
        _rect((x, y, z), (0, 0, sz), (0, sy, 0), albedo * 0.8),  # left
        _rect((x + sx, y, z), (0, 0, sz), (0, sy, 0), albedo * 0.8),  # right
        _rect((x, y, z), (sx, 0, 0), (0, 0, sz), albedo * 1.1),  # top
    ]


def room(offset: tuple[float, float] = (0.0, 0.0)) -> list[Rect]:
    """One room in the camera frame (x right, y down, z forward), shifted by ``offset`` = (dx, dz) metres.

    The unshifted room fills the 480x640 view: a back wall at z = 4 m, the floor 1.2 m below the camera,
    two boxes and a tilted panel. Rooms shifted by at least (5.2, 0) or (0, 4.6) are hidden from the camera.
    """
    dx, dz = offset
    rects = [
        _rect((-2.4, -1.8, 4.0), (4.8, 0, 0), (0, 3.0, 0), 0.7),  # back wall
        _rect((-2.4, 1.2, 0.3), (4.8, 0, 0), (0, 0, 3.7), 0.5),  # floor
        *_box((-1.3, 0.4, 2.2), (0.8, 0.8, 0.8), 0.9),
        *_box((0.5, 0.7, 2.8), (0.7, 0.5, 0.6), 0.3),
        _rect((-0.2, 0.1, 3.3), (0.9, 0, 0.25), (0, 0.9, 0.25), 0.6),  # tilted panel
    ]
    shift = np.array([dx, 0.0, dz])
    return [Rect(r.origin + shift, r.u, r.v, r.albedo) for r in rects]


def scene(num_rooms: int) -> list[Rect]:
    """``num_rooms`` rooms: the visible one first, then hidden ones on a grid behind and beside it."""
    offsets = sorted(
        ((5.2 * i, 4.6 * j) for i in range(-3, 4) for j in range(0, 4)), key=lambda o: (math.hypot(*o), o)
    )
    if num_rooms > len(offsets):
        raise ValueError(f"at most {len(offsets)} rooms")
    return [rect for offset in offsets[:num_rooms] for rect in room(offset)]


def intrinsics() -> np.ndarray:
    return np.array([[FOCAL, 0.0, CX], [0.0, FOCAL, CY], [0.0, 0.0, 1.0]])


def render(rects: list[Rect], hw: tuple[int, int] = ORIGINAL_HW) -> tuple[np.ndarray, np.ndarray]:
    """Ray-casts the scene: (H, W) depth in metres (0 where no surface) and an (H, W) shade in [0, 1]."""
    height, width = hw
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([(cols - CX) / FOCAL, (rows - CY) / FOCAL, np.ones_like(cols)], axis=-1).reshape(-1, 3)
    depth = np.full(rays.shape[0], np.inf)
    shade = np.zeros(rays.shape[0])
    light = np.array([0.3, -1.0, -0.4]) / np.linalg.norm([0.3, -1.0, -0.4])
    for rect in rects:
        normal = rect.normal
        denom = rays @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (rect.origin @ normal) / denom  # ray z = 1, so t is the depth
        hit = np.isfinite(t) & (t > 0) & (t < depth)
        if not hit.any():
            continue
        local = rays[hit] * t[hit, None] - rect.origin
        gram = np.array([[rect.u @ rect.u, rect.u @ rect.v], [rect.u @ rect.v, rect.v @ rect.v]])
        ab = np.linalg.solve(gram, np.stack([local @ rect.u, local @ rect.v]))
        inside = (ab >= 0).all(0) & (ab <= 1).all(0)
        index = np.flatnonzero(hit)[inside]
        depth[index] = t[index]
        a, b = ab[0, inside] * np.linalg.norm(rect.u), ab[1, inside] * np.linalg.norm(rect.v)
        checker = ((np.floor(a / 0.25) + np.floor(b / 0.25)) % 2) * 0.25 + 0.75
        shade[index] = rect.albedo * checker * (0.35 + 0.65 * abs(normal @ light))
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return depth.reshape(height, width), shade.reshape(height, width)


def sample_points(
    rects: list[Rect], count: int, rng: np.random.Generator, noise: float = 0.003
) -> np.ndarray:
    """(count, 3) points uniform by area on the rectangles, with Gaussian noise of ``noise`` metres."""
    areas = np.array([r.area for r in rects])
    which = rng.choice(len(rects), size=count, p=areas / areas.sum())
    a, b = rng.random((2, count))
    origin = np.stack([r.origin for r in rects])[which]
    u = np.stack([r.u for r in rects])[which]
    v = np.stack([r.v for r in rects])[which]
    points = origin + a[:, None] * u + b[:, None] * v + rng.normal(0.0, noise, (count, 3))
    return points.astype(np.float32)


def make_batch(num_points: int, net_hw: tuple[int, int], num_rooms: int = 1, seed: int = 0) -> Any:
    """A one-pair :class:`PairBatch` of the synthetic scene; the image and depth show the first room only."""
    import cv2
    import torch

    from dmm_align.types import PairBatch

    rng = np.random.default_rng(seed)
    depth, shade = render(room())
    shade = np.clip(shade + rng.normal(0.0, 0.02, shade.shape), 0.0, 1.0).astype(np.float32)
    height, width = net_hw
    image = cv2.resize(shade, (width, height), interpolation=cv2.INTER_AREA)
    image = image - image.mean()
    points = sample_points(scene(num_rooms), num_points, rng)
    return PairBatch(
        image=torch.from_numpy(image)[None, None],
        depth=torch.from_numpy(depth.astype(np.float32))[None],
        intrinsics=torch.from_numpy(intrinsics().astype(np.float32))[None],
        image_scale=torch.tensor([[width / ORIGINAL_HW[1], height / ORIGINAL_HW[0]]], dtype=torch.float32),
        points=torch.from_numpy(points),
        lengths=torch.tensor([num_points]),
        cloud_to_image=torch.eye(4)[None],
        scene=["synthetic_room"],
        pair_id=[f"synthetic_room_{num_points}"],
        overlap=torch.tensor([1.0]),
    )


def synthetic_correspondences(batch: Any, count: int, inlier_ratio: float, seed: int = 0) -> Any:
    """``count`` correspondences of the batch's cloud: a share projected exactly (+1 px noise), the rest
    random pixels (outliers)."""
    import torch

    from dmm_align.types import Correspondences

    gen = torch.Generator().manual_seed(seed)
    points = batch.points_of(0)
    k = batch.intrinsics[0]
    projected = points @ k.T
    pixels = projected[:, :2] / projected[:, 2:]
    visible = torch.nonzero(
        (points[:, 2] > 0.1) & (pixels[:, 0] >= 0) & (pixels[:, 0] < ORIGINAL_HW[1])
        & (pixels[:, 1] >= 0) & (pixels[:, 1] < ORIGINAL_HW[0])
    ).squeeze(1)
    num_in = int(round(count * inlier_ratio))
    inl = visible[torch.randperm(len(visible), generator=gen)[:num_in]]
    out = torch.randint(len(points), (count - num_in,), generator=gen)
    sizes = torch.tensor([ORIGINAL_HW[1], ORIGINAL_HW[0]], dtype=torch.float32)
    pix = torch.cat([
        pixels[inl] + torch.randn(len(inl), 2, generator=gen), torch.rand(len(out), 2, generator=gen) * sizes
    ])
    return Correspondences(
        pixels=pix, points=torch.cat([points[inl], points[out]]), weights=torch.ones(count),
        batch_index=torch.zeros(count, dtype=torch.long),
    )


# ----------------------------------------------------------------------------------------------------------
# the step under the profiler


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


def profiled_step(model: Any, batch: Any) -> tuple[dict[str, float], float, Any]:
    """One inference step, ``model.model_step(batch, "test")``, under the CPU profiler.

    Returns:
        the CPU time in ms of each stage range (:data:`STEP_STAGES`, 0 where it did not run, plus any other
        ``dmm.*`` range under its full name), the step's wall time in seconds, and the step's output.
    """
    from torch.profiler import ProfilerActivity, profile

    from dmm_align.profiling import STAGE_PREFIX as prefix

    if prefix != STAGE_PREFIX:
        raise RuntimeError(f"the step's profiler ranges start with {prefix!r}, not {STAGE_PREFIX!r}")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        output = model.model_step(batch, "test")
        wall = time.perf_counter() - start
    stages = dict.fromkeys(STEP_STAGES, 0.0)
    for event in prof.events():
        if event.name.startswith(STAGE_PREFIX):
            stages[event.name] = stages.get(event.name, 0.0) + event.cpu_time_total / 1000.0  # us -> ms
    return {name: round(value, 3) for name, value in stages.items()}, wall, output


def formulation_inputs(batch: Any, output: Any) -> tuple | None:
    """The fine formulation's inputs in this step, read from the fine stage's own assignment (round 0):
    ``(scores, row_mask, col_mask, pair_seeds)``; None without a fine stage."""
    from dmm_align.models.matching.fine import pair_seeds

    assignment = output.rounds[0].assignment
    if assignment is None:
        return None
    return assignment.scores, assignment.row_mask, assignment.col_mask, pair_seeds(batch, assignment.pair_batch)


def time_alone(fn: Callable[[], Any]) -> float:
    """Seconds of one call of ``fn``."""
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def pairs_per_node_coarse(cfg: Any, coarse: Any) -> Any:
    """A new coarse stage for the scaling test: the model's coarse settings and weights, with a selection
    rule that pairs every usable node with its ``topk`` most similar patches, so the candidate pairs grow
    with the nodes (the model's rule, mutual top-k, caps them near 3 per patch)."""
    import torch
    from omegaconf import OmegaConf

    from dmm_align.models.matching.coarse import CoarseMatching

    class PairsPerNodeCoarse(CoarseMatching):
        @torch.no_grad()
        def select(self, similarity: Any, node_valid: Any) -> tuple[Any, Any]:
            k = min(self.topk, similarity.shape[0])
            img_patch = similarity.topk(k, dim=0).indices  # (k, N_c)
            node = torch.arange(similarity.shape[1], device=similarity.device).expand(k, -1)
            keep = node_valid[None].expand(k, -1)
            return img_patch[keep], node[keep]

    settings = OmegaConf.to_container(cfg.model.coarse, resolve=True)
    variant = PairsPerNodeCoarse(**{key: value for key, value in settings.items() if not key.startswith("_")})
    variant.load_state_dict(coarse.state_dict())
    return variant.eval()


def with_coarse(model: Any, coarse: Any) -> Any:
    """A new model of ``model``'s stages with another coarse stage (``model`` is left as it is)."""
    from dmm_align.models.module import RegistrationModule

    return RegistrationModule(
        image_backbone=model.image_backbone, point_backbone=model.point_backbone, coarse=coarse,
        fine=model.fine, extraction=model.extraction, refinement=model.refinement, hinge=model.hinge,
        geometry=model.geometry, teacher=model.teacher, pose_solver=model.pose_solver,
        loop=model.loop, loss_weights=model.loss_weights,
        optimizer=model.optimizer_factory, scheduler=model.scheduler_factory,
        val_ransac_iterations=model.val_ransac_iterations, calibrate_neighbors=model.calibrate_neighbors,
        name=model.preset_name,
    ).eval()


# ----------------------------------------------------------------------------------------------------------
# measurement helpers


def summarize(runs: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per key: median, min, max over the runs (ms); a key missing from a run (a range that did not run
    then) counts as 0 there."""
    keys = list(dict.fromkeys(key for r in runs for key in r))
    return {
        key: {
            "median": round(statistics.median(r.get(key, 0.0) for r in runs), 3),
            "min": round(min(r.get(key, 0.0) for r in runs), 3),
            "max": round(max(r.get(key, 0.0) for r in runs), 3),
        }
        for key in keys
    }


def memory_status() -> dict[str, float]:
    """Current and peak resident set of this process, MiB (``/proc/self/status``, else ``ru_maxrss``)."""
    try:
        lines = Path("/proc/self/status").read_text().splitlines()
        fields = dict(line.split(":", 1) for line in lines if line.startswith("Vm"))
        return {
            "rss_mib": round(int(fields["VmRSS"].split()[0]) / 1024, 1),
            "peak_rss_mib": round(int(fields["VmHWM"].split()[0]) / 1024, 1),
        }
    except (OSError, KeyError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
        return {"rss_mib": float("nan"), "peak_rss_mib": round(peak, 1)}


def count_params(module: Any) -> int:
    return sum(p.numel() for p in module.parameters())


PARAMETER_STAGES = (
    "image_backbone", "point_backbone", "coarse", "fine", "extraction", "refinement", "hinge", "geometry",
    "teacher", "pose_solver",
)


def parameter_counts(model: Any) -> dict[str, int]:
    """Parameters per stage of the model, and their total."""
    counts = {name: count_params(getattr(model, name)) for name in PARAMETER_STAGES}
    counts["total"] = count_params(model)
    return counts


def overrides(preset: str, scale: str) -> list[str]:
    """The ``eval`` overrides of a preset at a scale (no logger; the run folder is never written)."""
    return [f"model={preset}", f"scale={scale}", "logger=none", "paths.run_dir=/tmp/dmm_align_bench"]


def build(preset: str, scale: str) -> tuple[Any, Any]:
    """Composes ``eval`` with the preset and scale and builds the model in eval mode (seed 0)."""
    import torch

    from dmm_align.config import compose
    from dmm_align.tasks import build_model

    cfg = compose("eval", overrides(preset, scale))
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    return cfg, model


def timed_pass(
    model: Any, batch: Any, pose_corrs: dict[str, Any]
) -> tuple[dict[str, float], dict[str, Any], tuple | None]:
    """One profiled inference step, then the parts timed alone, printing each stage's time.

    Returns the times (ms: every stage range, ``other``, ``step``, ``pyramid``, ``formulation``, the
    synthetic poses, ``total``), the counts (points, nodes, patch pairs, correspondences) and the fine
    formulation's inputs of this step (None without a fine stage).

    Args:
        model: the built model, in eval mode, inside ``torch.no_grad``.
        batch: the pair.
        pose_corrs: synthetic correspondences to time the pose solver on, by result key (``pose`` first).
    """
    stages, wall, output = profiled_step(model, batch)
    for name in ("dmm.encode.image", "dmm.encode.points", "dmm.coarse", "dmm.fine"):
        _log(f" {name[len(STAGE_PREFIX):]} {stages[name]:.0f} ms", end="")
    build_pyramid = getattr(model.point_backbone, "build_pyramid", None)
    pyramid = time_alone(lambda: build_pyramid(batch.points, batch.lengths)) if build_pyramid else 0.0
    inputs = formulation_inputs(batch, output)
    formulation = time_alone(lambda: model.fine.formulation(*inputs)) if inputs is not None else 0.0
    _log(f" (formulation alone {formulation * 1000:.0f} ms)", end="")
    pose_times, pose_inliers = {}, {}
    for key, corr in pose_corrs.items():
        begin = time.perf_counter()
        pose = model.pose_solver(corr, batch.intrinsics, batch.batch_size)
        pose_times[key] = _ms(time.perf_counter() - begin)
        pose_inliers[key] = int(pose.num_inliers[0]) if pose.num_inliers is not None else None
        _log(f" {key} {pose_times[key]:.0f} ms", end="")
    step = _ms(wall)
    times = {
        **stages,
        "other": round(max(step - sum(stages.values()), 0.0), 3),
        "step": step,
        "pyramid": _ms(pyramid),
        "formulation": _ms(formulation),
        **pose_times,
    }
    in_total = [name for name in stages if name not in TOTAL_EXCLUDES]
    times["total"] = round(sum(times[name] for name in in_total) + times["other"] + times.get("pose", 0.0), 3)
    assignment = output.rounds[0].assignment
    counts = {
        "points": int(batch.points.shape[0]),
        "nodes": int(output.coarse.node_patches.node_valid.shape[0]) if output.coarse is not None else 0,
        "patch_pairs": int(assignment.scores.shape[0]) if assignment is not None else 0,
        "fine_matrix": list(assignment.scores.shape[1:]) if assignment is not None else [],
        "model_correspondences": len(output.correspondences),
        "model_pose_success": bool(output.pose.success[0]) if output.pose is not None else False,
        "synthetic_pose_inliers": pose_inliers,
    }
    return times, counts, inputs


def pose_inputs(batch: Any, count: int, ratios: list[float]) -> dict[str, Any]:
    """Synthetic correspondences per inlier ratio, keyed ``pose`` (the first) then ``pose_inliers_<pct>``."""
    keys = ["pose", *(f"pose_inliers_{round(ratio * 100)}" for ratio in ratios[1:])]
    return {key: synthetic_correspondences(batch, count, ratio) for key, ratio in zip(keys, ratios)}


def repeat(
    label: str, repeats: int, fn: Callable[[], tuple[dict[str, float], dict[str, Any], tuple | None]]
) -> tuple[list[dict[str, float]], dict[str, Any], tuple | None]:
    """One warm-up then ``repeats`` timed calls of ``fn`` (which prints its stages), one line per call.

    Returns the timed runs, the last call's counts and its formulation inputs.
    """
    runs, counts, inputs = [], {}, None
    for index in range(repeats + 1):
        _log(f"[{label}] {'warm-up' if index == 0 else f'run {index}/{repeats}'}:", end="")
        inputs = None  # the previous call's tensors go before the next call allocates its own
        times, counts, inputs = fn()
        _log("")
        if index:
            runs.append(times)
    return runs, counts, inputs


def formulation_times(
    scale: str,
    inputs: tuple,
    repeats: int,
    label: str,
    names: list[str] | None = None,
    iterations: int | None = None,
) -> dict[str, Any]:
    """Each formulation on the same captured ``(scores, row_mask, col_mask, pair_seeds)``.

    ``repeats`` timed runs after a warm-up; when the warm-up itself takes over a second it counts as the
    first run (warm-up effects are milliseconds, and Sinkhorn at the paper scale takes seconds).

    Args:
        scale: the scale of the formulation configs.
        inputs: the formulation's inputs, read from a step's fine assignment (:func:`formulation_inputs`).
        repeats: timed runs.
        label: progress prefix.
        names: formulations to time (default all of :data:`FORMULATION_PRESETS`).
        iterations: the Sinkhorn iterations of the formulations that have them (the scaling test; cost is
            linear in them), given when building the formulation.
    """
    import torch
    from hydra.utils import instantiate

    from dmm_align.config import compose

    results = {}
    for name in names if names is not None else FORMULATION_PRESETS:
        preset = FORMULATION_PRESETS[name]
        cfg = compose("eval", overrides(preset, scale))
        torch.manual_seed(0)
        node = cfg.model.fine.formulation
        extra = {"iterations": int(iterations)} if iterations is not None and "iterations" in node else {}
        formulation = instantiate(node, _convert_="partial", **extra).eval()
        runs: list[float] = []
        warm = False
        while len(runs) < repeats:
            start = time.perf_counter()
            formulation(*inputs)
            elapsed = time.perf_counter() - start
            if warm or elapsed > 1.0:
                runs.append(_ms(elapsed))
            warm = True
        results[name] = {
            "iterations": getattr(formulation, "iterations", None),
            "runs_ms": runs,
            "median": round(statistics.median(runs), 3),
            "min": min(runs),
            "max": max(runs),
        }
        _log(f"[{label}] formulation {name}: median {results[name]['median']:.0f} ms")
    return results


# ----------------------------------------------------------------------------------------------------------
# workers (each in its own process)


def worker_scale(
    scale: str, repeats: int, pose_count: int, pose_ratios: list[float], formulations: bool
) -> dict[str, Any]:
    """Per-stage latency, memory and parameters of matr_baseline at one scale."""
    import torch

    memory_start = memory_status()
    cfg, model = build("matr_baseline", scale)
    memory_built = memory_status()
    net_hw = (int(cfg.scale.image_height), int(cfg.scale.image_width))
    num_points = int(cfg.scale.point_cap)
    batch = make_batch(num_points, net_hw)
    pose_corrs = pose_inputs(batch, pose_count, pose_ratios)
    _log(f"[{scale}] image {net_hw[0]}x{net_hw[1]}, {num_points} points, {repeats} runs after 1 warm-up")
    with torch.no_grad():
        runs, counts, inputs = repeat(scale, repeats, lambda: timed_pass(model, batch, pose_corrs))
        memory_inference = memory_status()
    result = {
        "scale": scale,
        "input": {
            "image_hw": list(net_hw), "original_hw": list(ORIGINAL_HW), "points": num_points,
            "patch_size": int(cfg.scale.patch_size), "patch_points": int(cfg.scale.patch_points),
            "fine_stride": int(cfg.scale.fine_stride), "voxel_size": float(cfg.scale.voxel_size),
            "ransac_iterations": int(model.pose_solver.iterations),
            "pose_correspondences": {
                "count": pose_count, "inlier_ratios": dict(zip(pose_corrs, pose_ratios)),
            },
        },
        "repeats": repeats,
        "counts": counts,
        "runs_ms": runs,
        "summary_ms": summarize(runs),
        "params": parameter_counts(model),
        "memory_mib": {
            "after_imports": memory_start["rss_mib"],
            "after_build": memory_built["rss_mib"],
            "peak_inference": memory_inference["peak_rss_mib"],
        },
    }
    if formulations and inputs is not None:
        with torch.no_grad():
            result["formulations"] = formulation_times(scale, inputs, repeats, scale)
        result["memory_mib"]["peak_with_formulations"] = memory_status()["peak_rss_mib"]
    return result


def loglog_slope(sizes: list[float], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(size)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.maximum(np.asarray(times, float), 1e-9))
    return float(np.polyfit(x, y, 1)[0])


def worker_scaling(
    scale: str,
    sizes: list[int],
    repeats: int,
    formulations: list[str],
    sinkhorn_iterations: int,
    modes: list[str],
) -> dict[str, Any]:
    """Point encoder and fine-stage time against the number of points, everything else fixed.

    Args:
        scale: the model's scale.
        sizes: cloud sizes.
        repeats: timed runs per number.
        formulations: formulations also timed alone on the ``pairs_per_node`` matrices.
        sinkhorn_iterations: their Sinkhorn iterations.
        modes: selection rules, from ``pairs_per_node`` (the gated one) and ``model_selection``.
    """
    import torch

    cfg, model = build("matr_baseline", scale)
    net_hw = (int(cfg.scale.image_height), int(cfg.scale.image_width))
    models = {"model_selection": model}
    if "pairs_per_node" in modes:
        models["pairs_per_node"] = with_coarse(model, pairs_per_node_coarse(cfg, model.coarse))
    rows = []
    with torch.no_grad():
        for size in sizes:
            rooms = max(1, round(size / ROOM_POINTS))
            batch = make_batch(size, net_hw, rooms)
            label = f"scaling {size}"
            _log(f"[{label}] {rooms} room(s), {repeats} runs after 1 warm-up")
            row: dict[str, Any] = {"points": size, "rooms": rooms}
            for mode in modes:
                run = lambda: timed_pass(models[mode], batch, {})  # noqa: E731
                runs, counts, inputs = repeat(f"{label} {mode}", repeats, run)
                for times in runs:
                    times["matching"] = round(times["dmm.coarse"] + times["dmm.fine"] + times["dmm.extract"], 3)
                row[mode] = {"counts": counts, "runs_ms": runs, "summary_ms": summarize(runs)}
                if "point_encoder" not in row:  # the point encoder does not depend on the selection rule
                    encoder_runs = [
                        {"point_encoder": times["dmm.encode.points"], "pyramid": times["pyramid"]} for times in runs
                    ]
                    row["point_encoder"] = {"runs_ms": encoder_runs, "summary_ms": summarize(encoder_runs)}
                if mode == "pairs_per_node" and formulations and inputs is not None:
                    row[mode]["formulations"] = formulation_times(
                        scale, inputs, repeats, label, formulations, sinkhorn_iterations
                    )
                del inputs
            rows.append(row)
    return {
        "scale": scale,
        "room_points": ROOM_POINTS,
        "repeats": repeats,
        "sinkhorn_iterations": sinkhorn_iterations,
        "rows": rows,
        "slopes": scaling_slopes(rows),
    }


SCALING_KEYS = {"coarse": "dmm.coarse", "fine": "dmm.fine", "formulation": "formulation", "matching": "matching"}
"""The scaling test's slopes (keys) and the run times they are fitted on (values)."""


def scaling_slopes(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Log-log slopes against points of the median times (and counts), per selection mode."""
    sizes = [row["points"] for row in rows]

    def slope(values: list[float]) -> float:
        return round(loglog_slope(sizes, values), 3)

    encoder = [row["point_encoder"]["summary_ms"] for row in rows]
    first_mode = next(mode for mode in ("pairs_per_node", "model_selection") if mode in rows[0])
    slopes: dict[str, Any] = {
        "point_encoder": slope([summary["point_encoder"]["median"] for summary in encoder]),
        "pyramid": slope([summary["pyramid"]["median"] for summary in encoder]),
        "nodes": slope([row[first_mode]["counts"]["nodes"] for row in rows]),
    }
    for mode in ("pairs_per_node", "model_selection"):
        if mode not in rows[0]:
            continue
        slopes[mode] = {
            key: slope([row[mode]["summary_ms"][name]["median"] for row in rows])
            for key, name in SCALING_KEYS.items()
        }
        pairs = [row[mode]["counts"]["patch_pairs"] for row in rows]
        slopes[mode]["patch_pairs"] = slope(pairs)
        fine = [row[mode]["summary_ms"]["dmm.fine"]["median"] for row in rows]
        varied = len(set(pairs)) > 1
        slopes[mode]["fine_against_pairs"] = round(loglog_slope(pairs, fine), 3) if varied else None
        for name in rows[0][mode].get("formulations", {}):
            medians = [row[mode]["formulations"][name]["median"] for row in rows]
            slopes[mode][f"formulation_{name}"] = slope(medians)
    return slopes


# ----------------------------------------------------------------------------------------------------------
# report


def _fmt(value: float) -> str:
    return f"{value:,.0f}" if value >= 100 else f"{value:.1f}"


def stage_table(result: dict[str, Any]) -> str:
    """Median / min / max per stage of one scale (stage ranges that never ran are left out)."""
    summary, ratios = result["summary_ms"], result["input"]["pose_correspondences"]["inlier_ratios"]
    count = result["input"]["pose_correspondences"]["count"]
    labels = dict(STAGE_LABELS)
    for key, ratio in ratios.items():
        labels[key] = f"pose: RANSAC P3P, {count} synthetic correspondences, {ratio:.0%} inliers"
    pose_rows = [key for key in ratios if key != "pose"]
    order = [
        "dmm.encode.image", "dmm.encode.points", "pyramid", "dmm.coarse", "dmm.fine", "formulation",
        *(name for name in STEP_STAGES if name not in {"dmm.encode.image", "dmm.encode.points", "dmm.coarse",
                                                        "dmm.fine", *TOTAL_EXCLUDES}),
        *sorted(name for name in summary if name.startswith(STAGE_PREFIX) and name not in STEP_STAGES),
        "other", "pose", "total", *pose_rows, *TOTAL_EXCLUDES, "step",
    ]
    keys = [k for k in order if k in summary and not (k.startswith(STAGE_PREFIX) and summary[k]["max"] == 0)]
    rows = [[labels.get(k, f"`{k}`"), *(_fmt(summary[k][stat]) for stat in ("median", "min", "max"))] for k in keys]
    return markdown_table(["stage", "median ms", "min ms", "max ms"], rows)


def write_report(payload: dict[str, Any], out: Path) -> str:
    """Writes ``latency.md`` from the payload and returns its text."""
    load = payload["load_average"]
    lines = [
        "# Inference latency of matr_baseline",
        "",
        f"- command: `{payload['command']}`",
        f"- machine: {payload['machine']}",
        f"- git commit: {payload['git_commit']}; date: {payload['date']}; "
        f"whole run {payload['wall_s']:.0f} s",
        f"- load average (1 min) at start / end: {load[0]:.2f} / {load[1]:.2f}"
        + (" (other jobs were running: timings are inflated and noisy)" if max(load) > 0.5 else ""),
        "- weights: random init (seed 0), eval mode, no grad: latency only. Input: one synthetic pair (a "
        "ray-cast room at 480x640, intrinsics 585/320/240, cloud sampled on its surfaces).",
        "- every number is the median of the runs after 1 warm-up (count per section); latency.json has "
        "every run.",
        "- stages: the CPU time of the model's own `dmm.*` profiler ranges in one `model_step(batch, \"test\")` "
        "under `torch.profiler` (which adds a few percent); the pair carries GT, so coarse and fine include "
        "their ground truth. Rows marked 'timed alone' are separate calls on the step's own inputs and are "
        "not in the total.",
        "- pose: RANSAC P3P (at most 50000 iterations; OpenCV stops once 99% confident, so its time depends "
        "on the inlier ratio) on synthetic correspondences of a realistic count; the first ratio is in the "
        "total.",
        "",
    ]
    for scale, result in payload["scales"].items():
        inp, counts = result["input"], result["counts"]
        lines += [
            f"## Scale `{scale}` ({result['repeats']} runs)",
            "",
            f"Image {inp['image_hw'][0]}x{inp['image_hw'][1]} (fine stride {inp['fine_stride']}), "
            f"{inp['points']:,} points (voxel {inp['voxel_size']} m), {counts['nodes']} nodes, "
            f"{counts['patch_pairs']} candidate patch pairs of {counts['fine_matrix'][0]} pixels x "
            f"{counts['fine_matrix'][1]} points, {counts['model_correspondences']} model correspondences.",
            "",
            stage_table(result),
            "",
        ]
        if counts["model_correspondences"] == 0:
            lines += [
                "The random-weight model gives no correspondence (fine mutual top-k needs cosine >= 0.75), "
                "so `dmm.pose` is the solver's early exit, and the coarse stage falls back to its best "
                f"{counts['patch_pairs']} pairs.",
                "",
            ]
        memory = result["memory_mib"]
        lines += [
            f"Resident memory (fresh process): {memory['after_imports']:,.0f} MiB after imports, "
            f"{memory['after_build']:,.0f} MiB after building the model, "
            f"peak {memory['peak_inference']:,.0f} MiB after the inference runs"
            + (
                f", {memory['peak_with_formulations']:,.0f} MiB after the formulation comparison."
                if "peak_with_formulations" in memory
                else "."
            ),
            "",
        ]
        if "formulations" in result:
            rows = [
                [name, str(value["iterations"] or "-"), *(_fmt(value[s]) for s in ("median", "min", "max"))]
                for name, value in result["formulations"].items()
            ]
            lines += [
                "Fine formulations alone on this scale's patch-pair scores (the fine stage's assignment "
                "of the last run; the same input for each):",
                "",
                markdown_table(["formulation", "iterations", "median ms", "min ms", "max ms"], rows),
                "",
            ]
    if payload["scales"]:
        names = list(next(iter(payload["scales"].values()))["params"])
        results = list(payload["scales"].values())
        rows = [[name, *(f"{result['params'][name]:,}" for result in results)] for name in names]
        lines += ["## Parameters", "", markdown_table(["component", *payload["scales"]], rows), ""]
    if payload.get("scaling"):
        lines += scaling_report(payload["scaling"], payload.get("scaling_allocator_check"))
    text = "\n".join(lines)
    (out / "latency.md").write_text(text)
    return text


def scaling_verdict(scaling: dict[str, Any]) -> tuple[float, bool]:
    """The gated slope (fine stage, pairs per node fixed) and whether it meets :data:`SLOPE_TARGET`."""
    gate = scaling["slopes"]["pairs_per_node"]["fine"]
    return gate, gate <= SLOPE_TARGET


def scaling_report(scaling: dict[str, Any], check: dict[str, Any] | None = None) -> list[str]:
    """The scaling section: the table per size, the slopes, the verdict, and the allocator check."""
    rows_data, slopes = scaling["rows"], scaling["slopes"]
    gate, passed = scaling_verdict(scaling)
    names = list(rows_data[0]["pairs_per_node"].get("formulations", {}))
    has_model = "model_selection" in rows_data[0]
    lines = [
        f"## Fine-stage scaling (scale `{scaling['scale']}`, {scaling['repeats']} runs)",
        "",
        f"The cloud grows at a fixed density, {scaling['room_points']:,} points per room, by adding rooms "
        "the camera does not see: the image, patch size and patch points stay fixed and the nodes grow with "
        "the points. With `pairs_per_node` every usable node is paired with its `coarse.topk` most similar "
        "patches (a second coarse stage with the model's weights), so the candidate patch pairs grow with "
        "the nodes; the model's own rule (mutual top-k, `model sel.`) caps them near 3 per image patch. "
        "Times in ms, from the `dmm.*` profiler ranges of one `model_step` per run; the formulation is "
        "timed alone on that step's scores"
        + (f"; the {', '.join(names)} formulation with {scaling['sinkhorn_iterations']} Sinkhorn iterations "
           "(cost is linear in them; the model uses 100)." if names else "."),
        "",
    ]
    headers = [
        "points", "nodes", "pairs", "point encoder", "coarse", "fine", "formulation alone",
        *[f"{name} formulation" for name in names],
        *(["pairs (model sel.)", "fine (model sel.)"] if has_model else []),
    ]
    rows = []
    for row in rows_data:
        fixed = row["pairs_per_node"]
        s = fixed["summary_ms"]
        model_sel = row.get("model_selection")
        rows.append([
            f"{row['points']:,}", str(fixed["counts"]["nodes"]), str(fixed["counts"]["patch_pairs"]),
            _fmt(row["point_encoder"]["summary_ms"]["point_encoder"]["median"]), _fmt(s["dmm.coarse"]["median"]),
            _fmt(s["dmm.fine"]["median"]), _fmt(s["formulation"]["median"]),
            *[_fmt(fixed["formulations"][name]["median"]) for name in names],
            *([str(model_sel["counts"]["patch_pairs"]), _fmt(model_sel["summary_ms"]["dmm.fine"]["median"])]
              if model_sel else []),
        ])
    fixed_slopes = slopes["pairs_per_node"]
    model_slopes = slopes.get("model_selection")
    rows.append([
        "**log-log slope**", f"{slopes['nodes']:.2f}", f"{fixed_slopes['patch_pairs']:.2f}",
        f"{slopes['point_encoder']:.2f}",
        *[f"{fixed_slopes[k]:.2f}" for k in ("coarse", "fine", "formulation")],
        *[f"{fixed_slopes[f'formulation_{name}']:.2f}" for name in names],
        *([f"{model_slopes['patch_pairs']:.2f}", f"{model_slopes['fine']:.2f}"] if model_slopes else []),
    ])
    lines += [
        markdown_table(headers, rows),
        "",
        f"**Fine stage: log-log slope {gate:.2f} against points (pairs per node fixed), target <= "
        f"{SLOPE_TARGET}: {'PASS' if passed else 'FAIL'}.** Against the candidate pairs instead: "
        f"{fixed_slopes['fine_against_pairs']:.2f}. Point encoder slope {slopes['point_encoder']:.2f}.",
        "",
    ]
    if check:
        check_gate, check_passed = scaling_verdict(check)
        check_slopes = check["slopes"]["pairs_per_node"]
        env = " ".join(f"`{key}={value}`" for key, value in check["env"].items())
        table = [
            [f"{row['points']:,}", str(row["pairs_per_node"]["counts"]["patch_pairs"]),
             *(_fmt(row["pairs_per_node"]["summary_ms"][key]["median"]) for key in ("dmm.fine", "formulation"))]
            for row in check["rows"]
        ]
        table.append(["**log-log slope**", f"{check_slopes['patch_pairs']:.2f}",
                      f"{check_slopes['fine']:.2f}", f"{check_slopes['formulation']:.2f}"])
        lines += [
            f"Allocator check: the same test in a process with {env}, so that glibc serves blocks over "
            "32 MiB from its heap and reuses them, instead of a fresh mmap (page faults, zeroed pages) at "
            "every call. The fine stage's temporaries pass 32 MiB between the smallest and the largest size:",
            "",
            markdown_table(["points", "pairs", "fine", "formulation alone"], table),
            "",
            f"Fine-stage slope with the heap allocator: {check_gate:.2f} "
            f"({'PASS' if check_passed else 'FAIL'} against {SLOPE_TARGET}).",
            "",
        ]
    return lines


# ----------------------------------------------------------------------------------------------------------
# command line


def _load_average() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _run_worker(argv: list[str], worker: str, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Runs ``worker`` in a fresh interpreter with the same arguments (so its peak memory is its own),
    with ``env`` added to the environment, and reads its JSON result."""
    with tempfile.TemporaryDirectory() as tmp:
        result_file = Path(tmp) / "result.json"
        command = [
            sys.executable, str(Path(__file__).resolve()), *argv,
            "--worker", worker, "--result-file", str(result_file),
        ]
        subprocess.run(command, check=True, cwd=ROOT, env={**os.environ, **(env or {})})
        return json.loads(result_file.read_text())


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Per-stage inference latency, peak memory and parameters of matr_baseline at each scale, "
        "and the fine stage's time against the number of points (log-log slope, target <= 1.2). Random "
        "weights, a synthetic pair built in the script; writes latency.json (every run) and latency.md.",
    )
    parser.add_argument("--scales", nargs="*", default=["cpu", "paper"], choices=["cpu", "paper"],
                        help="scales to measure (default: cpu paper; none: only the scaling test)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed runs per number at the cpu scale, after 1 warm-up (default 5)")
    parser.add_argument("--paper-repeats", type=int, default=3,
                        help="timed runs at the paper scale (default 3)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                        help="torch threads (default: all cores; use 1 when other jobs share the cores)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="output folder (default benchmarks/results)")
    parser.add_argument("--scaling-points", type=int, nargs="*", default=[10_000, 30_000, 100_000],
                        help="cloud sizes of the scaling test (default 10000 30000 100000; none: skip it)")
    parser.add_argument("--scaling-scale", default="cpu", choices=["cpu", "paper"],
                        help="scale of the scaling test (default cpu)")
    parser.add_argument("--scaling-repeats", type=int, default=3,
                        help="timed runs per size in the scaling test (default 3)")
    parser.add_argument("--scaling-formulations", nargs="*", default=["partial_ds_dustbin"],
                        choices=list(FORMULATION_PRESETS),
                        help="formulations also timed alone per size (default partial_ds_dustbin; "
                        "none: skip)")
    parser.add_argument("--scaling-sinkhorn-iterations", type=int, default=10,
                        help="Sinkhorn iterations of those formulations in the scaling test (default 10)")
    parser.add_argument("--scaling-modes", nargs="+", default=["pairs_per_node", "model_selection"],
                        choices=["pairs_per_node", "model_selection"],
                        help="patch-pair selection rules of the scaling test (default both)")
    parser.add_argument("--no-allocator-check", action="store_true",
                        help="skip the scaling test's rerun with glibc's mmap for large blocks off")
    parser.add_argument("--pose-count", type=int, default=2000,
                        help="synthetic correspondences for the pose stage (default 2000)")
    parser.add_argument("--pose-inliers", type=float, nargs="+", default=[0.5, 0.1],
                        help="their inlier ratios; the first is in the total (default 0.5 0.1)")
    parser.add_argument("--no-formulations", action="store_true",
                        help="skip the per-scale formulation comparison")
    add_allow_dirty(parser)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--result-file", type=Path, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    # the workers run on the parent's checkout and write only their --result-file: the parent checks for both
    commit = None if args.worker else require_committed_code(args.allow_dirty, [args.out])
    import torch

    torch.set_num_threads(args.threads)
    if args.worker:
        if args.worker.startswith("scale:"):
            scale = args.worker.split(":", 1)[1]
            repeats = args.paper_repeats if scale == "paper" else args.repeats
            result = worker_scale(
                scale, repeats, args.pose_count, args.pose_inliers, not args.no_formulations
            )
        elif args.worker == "scaling":
            result = worker_scaling(
                args.scaling_scale, args.scaling_points, args.scaling_repeats, args.scaling_formulations,
                args.scaling_sinkhorn_iterations, args.scaling_modes,
            )
        else:
            raise SystemExit(f"unknown worker {args.worker!r}")
        result["threads"] = torch.get_num_threads()
        write_json(args.result_file, result)
        return

    load = [_load_average()]
    started = time.time()
    payload: dict[str, Any] = {
        "benchmark": "latency",
        "command": shlex.join(["python", "benchmarks/latency.py", *argv]),
        "machine": machine_info(),
        "git_commit": commit,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "threads": args.threads,
        "weights": "random init (seed 0), eval mode, torch.no_grad: latency only",
        "input": "synthetic ray-cast room pair (480x640, intrinsics 585/320/240), built in the script",
        "scales": {},
        "scaling": None,
        "scaling_allocator_check": None,
    }
    for scale in args.scales:
        payload["scales"][scale] = _run_worker(argv, f"scale:{scale}")
        load.append(_load_average())
    if args.scaling_points:
        payload["scaling"] = _run_worker(argv, "scaling")
        load.append(_load_average())
        if not args.no_allocator_check:
            settings = " ".join(f"{key}={value}" for key, value in NO_MMAP.items())
            _log(f"allocator check: the scaling test again with {settings}")
            check = [*argv, "--scaling-modes", "pairs_per_node", "--scaling-formulations"]
            payload["scaling_allocator_check"] = {"env": NO_MMAP, **_run_worker(check, "scaling", NO_MMAP)}
            load.append(_load_average())
    payload["load_average"] = [load[0], load[-1]]
    payload["load_average_per_phase"] = load
    payload["wall_s"] = round(time.time() - started, 1)
    write_json(args.out / "latency.json", payload)
    write_report(payload, args.out)
    _log(f"wrote {args.out / 'latency.json'} and {args.out / 'latency.md'} in {payload['wall_s']:.0f} s")
    if payload["scaling"] is not None:
        for key, name in (("scaling", "default allocator"), ("scaling_allocator_check", "allocator check")):
            if payload.get(key):
                slope, passed = scaling_verdict(payload[key])
                verdict = "PASS" if passed else "FAIL"
                _log(f"fine-stage log-log slope, {name}: {slope:.2f} (target <= {SLOPE_TARGET}): {verdict}")


if __name__ == "__main__":
    main()
