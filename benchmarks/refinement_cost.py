"""What the loop's refinement rounds cost at inference, against the coarse + fine matching they refine.

    python benchmarks/refinement_cost.py [--scale paper] [--steps 1 2 4] [--candidates 2 4 8] [--repeats 3]

The preset ``geometry_diffusion`` (random weights: the time does not depend on them) runs one inference step
on ``benchmarks/latency.py``'s synthetic pair under the CPU profiler, for each DDIM step count (one per loop
round, ``model.loop.iterations``) and each number of candidates per pixel (``model.fine.num_candidates``).
From the model's profiler ranges: ``matching`` = coarse + fine, ``loop`` = every round's refine + extract +
hinge + geometry (round 0's extract and hinge included: a refinement round's pose is the hinge's), and
``refine`` alone. The issue's target: at the default step count the refinement with its poses adds at most
30 % to the matching, and grows linearly with pixels x k. Writes ``<out>/refinement_cost.{json,md}``
(``--out``, default ``benchmarks/results``; median over ``--repeats`` after one warm-up).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, machine_info, markdown_table, require_committed_code, write_json,
)
from latency import make_batch, profiled_step  # noqa: E402

from dmm_align.config import compose  # noqa: E402
from dmm_align.tasks import build_model  # noqa: E402

NAME = "refinement_cost"  # of the record file and its table in --out
LOOP_RANGES = ("dmm.refine", "dmm.extract", "dmm.hinge", "dmm.geometry")


def measure(scale: str, steps: int, candidates: int, repeats: int, points: int) -> dict[str, Any]:
    cfg = compose("eval", [
        "model=geometry_diffusion", f"scale={scale}", "logger=none", "paths.run_dir=/tmp/dmm_align_bench",
        f"model.loop.iterations={steps}", f"model.fine.num_candidates={candidates}",
    ])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = make_batch(points, (int(cfg.scale.image_height), int(cfg.scale.image_width)))
    runs = []
    with torch.no_grad():
        for attempt in range(repeats + 1):
            stages, wall, output = profiled_step(model, batch)
            if attempt:  # the first is a warm-up
                runs.append({
                    "matching": stages["dmm.coarse"] + stages["dmm.fine"],
                    "loop": sum(stages.get(name, 0.0) for name in LOOP_RANGES),
                    "refine": stages.get("dmm.refine", 0.0),
                    "step": wall * 1000.0,
                })
    median = {key: statistics.median(run[key] for run in runs) for key in runs[0]}
    assignment = output.rounds[0].assignment
    rows = int(assignment.row_mask.sum()) if assignment is not None else 0
    return {
        "scale": scale, "steps": steps, "candidates": candidates, "points": points, "rows": rows,
        "entries": rows * (candidates + 1), **{f"{key}_ms": value for key, value in median.items()},
        "loop_over_matching": median["loop"] / median["matching"] if median["matching"] else None,
    }


def markdown(result: dict[str, Any]) -> str:
    headers = ["steps", "k", "rows", "rows x (k+1)", "matching ms", "loop ms", "refine ms", "loop / matching",
               "step ms"]
    body = [[
        str(r["steps"]), str(r["candidates"]), str(r["rows"]), str(r["entries"]), f"{r['matching_ms']:.0f}",
        f"{r['loop_ms']:.0f}", f"{r['refine_ms']:.0f}", f"{100 * r['loop_over_matching']:.0f} %", f"{r['step_ms']:.0f}",
    ] for r in result["rows"]]
    return "\n".join([
        "# Refinement cost at inference",
        "",
        f"Scale `{result['scale']}`, {result['machine']}, commit {result['git_commit']}, median of {result['repeats']} "
        "runs. `matching` = coarse + fine; `loop` = every round's refine + extract + hinge + geometry (the "
        "refinement rounds' poses included); random weights on benchmarks/latency.py's synthetic pair.",
        "",
        f"`{result['command']}`",
        "",
        markdown_table(headers, body),
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", default="paper", choices=["cpu", "paper"])
    parser.add_argument("--steps", type=int, nargs="+", default=[1, 2, 4], help="DDIM steps (= loop rounds)")
    parser.add_argument("--candidates", type=int, nargs="+", default=[2, 4, 8], help="k per pixel (at the first step count)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--points", type=int, default=30000, help="points in the synthetic cloud")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=RESULTS, help=f"folder of {NAME}.{{json,md}}")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    commit = require_committed_code(args.allow_dirty, [args.out])
    if args.threads:
        torch.set_num_threads(args.threads)
    settings = [(s, 4) for s in args.steps] + [(args.steps[0], k) for k in args.candidates if k != 4]
    rows = []
    for steps, k in settings:
        rows.append(measure(args.scale, steps, k, args.repeats, args.points))
        print(f"steps {steps}, k {k}: loop {rows[-1]['loop_ms']:.0f} ms vs matching {rows[-1]['matching_ms']:.0f} ms")
    result = {
        "scale": args.scale, "repeats": args.repeats, "machine": machine_info(), "git_commit": commit,
        "command": "python benchmarks/refinement_cost.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "rows": rows,
    }
    write_json(args.out / f"{NAME}.json", result)
    (args.out / f"{NAME}.md").write_text(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
