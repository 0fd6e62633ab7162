"""DPnP (``dmm_align.geometry.dpnp``) against OpenCV's iterative ``solvePnP``: time and accuracy.

    python benchmarks/dpnp.py --threads 1
    python benchmarks/dpnp.py --counts 2000 --batches 1 --repeats 200 --threads 1

A benchmark, not a test: it measures on this machine and writes ``<out>/dpnp.json`` (settings, every
configuration's timings and errors) and ``<out>/dpnp.md`` (tables).

Input, built here: per sample a random cloud-to-camera pose, ``count`` pixels uniform in a 640x480 image
(intrinsics 585/585/320/240) lifted to depths uniform in [1, 5] m and moved to the cloud frame, 1 px
Gaussian noise on the pixels, and a fraction of outliers (default 30 %: random pixels >= 20 px from their
projection) at weight 0.05, inliers at weight 1. Every sample starts 5 degrees / 10 cm off its truth.

Timed, float32, one torch thread by default:

- ``DPnP fwd+bwd``: ``dpnp(..., iterations=10, huber=3)`` with pixels, points and weights requiring grad,
  then ``torch.autograd.grad`` of the pose loss ``|R - R_gt|_F^2 + |t - t_gt|^2`` to the three inputs;
- ``DPnP fwd``: the same call under ``torch.no_grad`` (the solve alone);
- ``OpenCV``: ``cv2.solvePnP(SOLVEPNP_ITERATIVE, useExtrinsicGuess)`` from the same start on the same
  matches (it takes no weights, so the outliers count fully), one call per sample, float64;
- ``RANSAC init``: :func:`initial_pose_ransac` on each sample's 200 highest-weight matches, timed apart.

Each timing is the median of ``--repeats`` rounds after warm-up rounds; a round runs every timed function
once (round-robin), so all of them see the same load on this shared machine.

Errors against the truth, median over the batch's samples; the rotation angle is
``2 asin(|R - R_gt|_F / (2 sqrt 2))`` (exact, and precise near zero unlike ``acos`` of the trace).
``OpenCV inliers`` is the same OpenCV call on the inliers alone (an oracle: what the weights aim at).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable


def _threads_argument(argv: list[str]) -> str:
    """The ``--threads`` value of the command line (default 1), read before torch is imported."""
    for i, arg in enumerate(argv):
        if arg == "--threads" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--threads="):
            return arg.split("=", 1)[1]
    return "1"


# OpenMP reads OMP_NUM_THREADS when torch loads; torch.set_num_threads later is not enough here: with the
# default (2 on this machine) an OpenMP worker stays spinning after parallel regions and competes with the
# timed thread, which made fwd+bwd 2-3x slower on the shared cores.
os.environ["OMP_NUM_THREADS"] = _threads_argument(sys.argv[1:])

import cv2  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, machine_info, markdown_table, require_committed_code, write_json,
)

from dmm_align.geometry import (  # noqa: E402
    apply_transform,
    backproject,
    inverse_transform,
    make_transform,
    random_rigid_transform,
    so3_exp,
)
from dmm_align.geometry.dpnp import dpnp, initial_pose_ransac  # noqa: E402
from dmm_align.geometry.pnp import solve_pnp_iterative  # noqa: E402

K = torch.tensor([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
SIZE = torch.tensor([639.0, 479.0], dtype=torch.float64)
TARGET_MS = 5.0
TARGET_COUNT = 2000


def scene(count: int, noise: float, outlier_fraction: float, seed: int) -> dict[str, torch.Tensor]:
    """One synthetic sample (float64): truth, start (5 deg / 10 cm off), pixels, points, weights, outliers."""
    g = torch.Generator().manual_seed(seed)
    truth = random_rigid_transform(math.pi, 1.0, generator=g, dtype=torch.float64)
    clean = torch.rand(count, 2, generator=g, dtype=torch.float64) * SIZE
    depth = torch.rand(count, generator=g, dtype=torch.float64) * 4.0 + 1.0
    points = apply_transform(backproject(clean, depth, K), inverse_transform(truth))
    pixels = clean + noise * torch.randn(count, 2, generator=g, dtype=torch.float64)
    outliers = torch.arange(count) < int(round(outlier_fraction * count))
    todo = outliers.clone()
    while bool(todo.any()):  # resample until every outlier is >= 20 px from its projection
        candidate = torch.rand(count, 2, generator=g, dtype=torch.float64) * SIZE
        take = todo & ((candidate - clean).norm(dim=-1) > 20.0)
        pixels = torch.where(take[:, None], candidate, pixels)
        todo &= ~take
    axis = torch.randn(3, generator=g, dtype=torch.float64)
    shift = torch.randn(3, generator=g, dtype=torch.float64)
    rotation = so3_exp(axis / axis.norm() * math.radians(5.0)) @ truth[:3, :3]
    start = make_transform(rotation, truth[:3, 3] + shift / shift.norm() * 0.10)
    weights = torch.where(outliers, 0.05, 1.0).to(torch.float64)
    return {"truth": truth, "start": start, "pixels": pixels, "points": points, "weights": weights,
            "outliers": outliers}


def errors(estimate: torch.Tensor, truth: torch.Tensor) -> tuple[float, float]:
    """Rotation error (deg) and translation error (mm) of (4, 4) poses."""
    estimate, truth = estimate.double(), truth.double()
    chord = torch.linalg.norm(estimate[:3, :3] - truth[:3, :3]) / (2.0 * math.sqrt(2.0))
    angle = math.degrees(2.0 * math.asin(min(float(chord), 1.0)))
    return angle, 1000.0 * float(torch.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


def opencv_iterative(pixels: torch.Tensor, points: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
    """``cv2.solvePnP(SOLVEPNP_ITERATIVE)`` with zero distortion from ``start`` (useExtrinsicGuess)."""
    return solve_pnp_iterative(pixels, points, K, start)


def round_robin_ms(
    fns: dict[str, Callable[[], Any]], repeats: int, warmup: int
) -> dict[str, dict[str, float]]:
    """Times every function once per round, ``repeats`` rounds after ``warmup``: median, p10, p90 (ms).

    Round-robin rather than one function after the other: on this shared 2-core machine the speed of a
    process jumps by 2-3x for seconds at a time (other jobs' scheduling), and interleaving makes every
    function see the same conditions, so the comparison holds even when the absolute times move.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            begin = time.perf_counter()
            fn()
            times[name].append(1000.0 * (time.perf_counter() - begin))
    summary = {}
    for name, values in times.items():
        values.sort()
        summary[name] = {"median": statistics.median(values), "p10": values[len(values) // 10],
                         "p90": values[min(len(values) - 1, (9 * len(values)) // 10)], "repeats": repeats}
    return summary


def median_errors(poses: list[torch.Tensor], truths: list[torch.Tensor]) -> dict[str, float]:
    pairs = [errors(p, t) for p, t in zip(poses, truths)]
    return {"rotation_deg": statistics.median(r for r, _ in pairs),
            "translation_mm": statistics.median(t for _, t in pairs),
            "max_rotation_deg": max(r for r, _ in pairs), "max_translation_mm": max(t for _, t in pairs)}


def configuration(count: int, batch: int, args: argparse.Namespace) -> dict[str, Any]:
    """Timings and errors of one (correspondences, batch) cell."""
    samples = [scene(count, args.noise, args.outlier_fraction, seed=args.seed * 100_000 + 1000 * count + b)
               for b in range(batch)]
    keys = ("truth", "start", "pixels", "points", "weights")
    stack = {key: torch.stack([s[key] for s in samples]) for key in keys}
    f32 = {key: value.float() for key, value in stack.items()}
    intrinsics = K.float()
    leaves = [f32["pixels"].clone().requires_grad_(), f32["points"].clone().requires_grad_(),
              f32["weights"].clone().requires_grad_()]

    def forward_backward():
        result = dpnp(*leaves, intrinsics, f32["start"], iterations=args.iterations, huber=args.huber)
        gap_r = result.transform[:, :3, :3] - f32["truth"][:, :3, :3]
        gap_t = result.transform[:, :3, 3] - f32["truth"][:, :3, 3]
        loss = gap_r.square().sum() + gap_t.square().sum()
        return result, torch.autograd.grad(loss, leaves)

    def forward():
        with torch.no_grad():
            return dpnp(f32["pixels"], f32["points"], f32["weights"], intrinsics, f32["start"],
                        iterations=args.iterations, huber=args.huber)

    def opencv_all():
        return [opencv_iterative(s["pixels"], s["points"], s["start"]) for s in samples]

    def opencv_inliers():
        return [opencv_iterative(s["pixels"][~s["outliers"]], s["points"][~s["outliers"]], s["start"])
                for s in samples]

    def ransac():
        return initial_pose_ransac(f32["pixels"], f32["points"], f32["weights"], intrinsics, top=args.top)

    result, grads = forward_backward()
    assert all(bool(torch.isfinite(g).all()) for g in grads), "non-finite DPnP gradient"
    least_squares = dpnp(f32["pixels"], f32["points"], f32["weights"], intrinsics, f32["start"],
                         iterations=args.iterations)
    ransac_pose, ransac_ok = ransac()
    from_ransac = dpnp(f32["pixels"], f32["points"], f32["weights"], intrinsics, ransac_pose,
                       iterations=args.iterations, huber=args.huber)
    truths = list(stack["truth"])
    timings = round_robin_ms(
        {"dpnp_forward_backward": forward_backward, "dpnp_forward": forward, "opencv_iterative": opencv_all,
         "opencv_iterative_inliers": opencv_inliers},
        args.repeats, args.warmup,
    )
    timings.update(round_robin_ms({"ransac_init": ransac}, max(3, args.repeats // 10), 1))
    accuracy = {
        "start": median_errors(list(stack["start"]), truths),
        "dpnp": median_errors(list(result.transform.detach()), truths),
        "dpnp_least_squares": median_errors(list(least_squares.transform), truths),
        "opencv_iterative": median_errors(opencv_all(), truths),
        "opencv_iterative_inliers": median_errors(opencv_inliers(), truths),
        "ransac_init": median_errors(list(ransac_pose), truths),
        "dpnp_from_ransac": median_errors(list(from_ransac.transform), truths),
    }
    return {
        "correspondences": count, "batch": batch, "timings_ms": timings, "errors": accuracy,
        "dpnp_success": int(result.success.sum()), "dpnp_converged": int(result.converged.sum()),
        "dpnp_iterations": [int(i) for i in result.iterations], "ransac_success": int(ransac_ok.sum()),
    }


def fmt(value: float) -> str:
    return f"{value:.3g}" if value < 100 else f"{value:,.0f}"


def time_cell(timing: dict[str, float]) -> str:
    return f"{fmt(timing['median'])} ({fmt(timing['p10'])})"


def markdown(payload: dict[str, Any]) -> str:
    settings = payload["settings"]
    target = payload["target"]
    lines = [
        "# DPnP vs OpenCV iterative solvePnP",
        "",
        f"- command: `{payload['command']}`",
        f"- machine: {payload['machine']}; OMP_NUM_THREADS={payload['omp_num_threads']} (set by the script)",
        f"- git commit: {payload['git_commit']}; date: {payload['date']}; "
        f"whole run {payload['wall_s']:.0f} s",
        f"- load average (1 min) at start / end: {payload['load_average'][0]:.2f} / "
        f"{payload['load_average'][1]:.2f} (2 cores; other jobs running inflate and spread the timings)",
        f"- input: {settings['noise_px']} px noise, {100 * settings['outlier_fraction']:.0f} % outliers at "
        f"weight 0.05 (inliers 1), start 5 deg / 10 cm off; DPnP float32, at most {settings['iterations']} "
        f"iterations, Huber {settings['huber_px']} px, exact-Hessian IFT backward; OpenCV float64, "
        "SOLVEPNP_ITERATIVE from the same start, one call per sample.",
        f"- every time is the median of {settings['repeats']} round-robin rounds (each round runs every "
        "timed function once, so all see the same load), p10 in parentheses (p90 in dpnp.json); errors "
        "are the median over the batch's samples.",
        "",
        f"**Target: {TARGET_COUNT} correspondences, batch 1, DPnP forward + backward <= {TARGET_MS:g} ms: "
        f"median {fmt(target['measured_ms'])} ms (p10 {fmt(target['measured_p10_ms'])} ms), "
        f"{'met' if target['met'] else 'NOT met'} (judged on the median).**",
        "",
        "## Time (ms)",
        "",
    ]
    rows = []
    for row in payload["rows"]:
        t = row["timings_ms"]
        rows.append([row["correspondences"], row["batch"], time_cell(t["dpnp_forward_backward"]),
                     time_cell(t["dpnp_forward"]), time_cell(t["opencv_iterative"]),
                     time_cell(t["opencv_iterative_inliers"]), time_cell(t["ransac_init"]),
                     "/".join(str(i) for i in sorted(set(row["dpnp_iterations"])))])
    lines.append(markdown_table(
        ["correspondences", "batch", "DPnP fwd+bwd", "DPnP fwd (no grad)", "OpenCV iterative (all)",
         "OpenCV iterative (inliers)", f"RANSAC init (top {settings['top']}, apart)", "DPnP iterations"],
        rows))
    lines += ["", "## Error against the truth (rotation deg / translation mm)", ""]
    rows = []
    for row in payload["rows"]:
        e = row["errors"]

        def cell(key: str) -> str:
            return f"{e[key]['rotation_deg']:.4f} / {e[key]['translation_mm']:.2f}"

        keys = ("start", "dpnp", "dpnp_least_squares", "opencv_iterative", "opencv_iterative_inliers",
                "ransac_init", "dpnp_from_ransac")
        rows.append([row["correspondences"], row["batch"], *(cell(key) for key in keys)])
    lines.append(markdown_table(
        ["correspondences", "batch", "start", "DPnP (Huber)", "DPnP (least squares)",
         "OpenCV iterative (all)", "OpenCV iterative (inliers, oracle)", "RANSAC init", "DPnP from RANSAC"],
        rows))
    lines += [
        "",
        "OpenCV's iterative solver has no weights, so on all matches the 30 % outliers pull it off; on the "
        "inliers alone it is the reference the weighted, robust DPnP should reach. DPnP least squares keeps "
        "the 0.05 outlier weights without Huber.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--counts", type=int, nargs="+", default=[500, 2000])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--repeats", type=int, default=100, help="timed rounds per configuration")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=10, help="DPnP iterations at most")
    parser.add_argument("--huber", type=float, default=3.0, help="DPnP Huber threshold in pixels")
    parser.add_argument("--noise", type=float, default=1.0, help="pixel noise sigma")
    parser.add_argument("--outlier-fraction", type=float, default=0.3)
    parser.add_argument("--top", type=int, default=200, help="matches handed to the RANSAC initializer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of dpnp.json and dpnp.md")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    commit = require_committed_code(args.allow_dirty, [args.out])

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    load_start = os.getloadavg()[0]
    began = time.perf_counter()
    rows = []
    for count in args.counts:
        for batch in args.batches:
            row = configuration(count, batch, args)
            t = {key: value["median"] for key, value in row["timings_ms"].items()}
            e = row["errors"]["dpnp"]
            print(f"{count:5d} x {batch}: DPnP fwd+bwd {t['dpnp_forward_backward']:.2f} ms, "
                  f"fwd {t['dpnp_forward']:.2f} ms, OpenCV {t['opencv_iterative']:.2f} ms, "
                  f"RANSAC {t['ransac_init']:.2f} ms; DPnP error "
                  f"{e['rotation_deg']:.4f} deg / {e['translation_mm']:.2f} mm", flush=True)
            rows.append(row)
    target_rows = [r for r in rows if r["correspondences"] == TARGET_COUNT and r["batch"] == 1]
    target_timing = target_rows[0]["timings_ms"]["dpnp_forward_backward"] if target_rows else None
    measured = target_timing["median"] if target_timing else math.nan
    payload = {
        "benchmark": "dpnp",
        "command": "python benchmarks/dpnp.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "git_commit": commit,
        "machine": machine_info(),
        "threads": torch.get_num_threads(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "load_average": [load_start, os.getloadavg()[0]],
        "wall_s": time.perf_counter() - began,
        "settings": {
            "iterations": args.iterations, "huber_px": args.huber, "noise_px": args.noise,
            "outlier_fraction": args.outlier_fraction, "outlier_weight": 0.05,
            "start_offset": "5 deg / 10 cm", "dtype": "float32", "hessian": "exact", "repeats": args.repeats,
            "warmup": args.warmup, "top": args.top, "seed": args.seed,
            "intrinsics": [[585, 0, 320], [0, 585, 240], [0, 0, 1]], "image": [480, 640], "depth_m": [1, 5],
        },
        "target": {"correspondences": TARGET_COUNT, "batch": 1, "max_ms": TARGET_MS, "measured_ms": measured,
                   "measured_p10_ms": target_timing["p10"] if target_timing else math.nan,
                   "met": bool(measured <= TARGET_MS)},
        "rows": rows,
    }
    write_json(args.out / "dpnp.json", payload)
    (args.out / "dpnp.md").write_text(markdown(payload))
    print(f"target {TARGET_COUNT} x 1 fwd+bwd <= {TARGET_MS} ms: {measured:.2f} ms, "
          f"{'met' if payload['target']['met'] else 'NOT met'}; wrote {args.out / 'dpnp.json'}")


if __name__ == "__main__":
    main()
