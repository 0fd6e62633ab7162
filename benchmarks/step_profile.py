"""Where a training step goes: per-stage forward and backward time, beside each stage's FLOP floor.

    python benchmarks/step_profile.py --presets matr_baseline strict_ds --threads 2

Every stage of the step runs inside a profiler range ``dmm.<stage>`` (``dmm_align/profiling.py``), so this
script reads the model's own ranges instead of re-running the step's order by hand:

- forward: the CPU time of each ``dmm.*`` range (innermost name, e.g. ``dmm.encode.image``);
- backward: each autograd node's time (``autograd::engine::evaluate_function: ...``) goes to the stage whose
  range held the forward op that made it (the two share the op's ``sequence_nr``); nodes with no forward op
  in a range (parameter gradient accumulation) are ``other``;
- the optimizer step (the preset's own optimizer, as training builds it; the records of commits up to 4dc25d3
  timed a per-tensor Adam) is timed as ``optimizer``;
- FLOP floor: the floating-point operations ``torch.utils.flop_counter.FlopCounterMode`` counts per stage
  module (matrix products and convolutions, forward and backward; elementwise work such as Sinkhorn's
  log-sum-exps is not counted), divided by this CPU's measured float32 matrix-product rate at the same
  thread count: the time the stage could not go below.

Batches are training batches of the synthetic benchmark (``bench_synthetic_seen_hour``'s recipe at
``scale=cpu``), after warm-up steps; medians over ``--repeats`` profiled steps. Appends one record per preset
to ``<out>/step_profile.json`` and rewrites ``step_profile.md``. A benchmark: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile, record_function
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, add_allow_dirty, append_record, machine_info, markdown_table, matmul_rate, model_for_training,
    require_committed_code,
)

from dmm_align.config import compose  # noqa: E402
from dmm_align.profiling import STAGE_PREFIX  # noqa: E402

# the stage modules whose FLOPs make each range's floor
STAGE_MODULES = {
    "dmm.encode.image": "image_backbone",
    "dmm.encode.points": "point_backbone",
    "dmm.coarse": "coarse",
    "dmm.fine": "fine",
    "dmm.hinge": "hinge",
    "dmm.refine": "refinement",
    "dmm.teacher": "teacher",
}


def _stage_of(event: Any) -> str | None:
    """The innermost ``dmm.*`` range around a profiler event, None outside every range."""
    parent = event
    while parent is not None:
        if parent.name.startswith(STAGE_PREFIX):
            return parent.name
        parent = parent.cpu_parent
    return None


def stage_times(events: list[Any]) -> dict[str, dict[str, float]]:
    """Forward and backward milliseconds per stage of one profiled step (see the module docstring)."""
    forward: dict[str, float] = defaultdict(float)
    backward: dict[str, float] = defaultdict(float)
    stage_of_sequence: dict[int, str] = {}
    for event in events:
        if event.name.startswith(STAGE_PREFIX):
            if _stage_of(event.cpu_parent) is None:  # only outermost occurrences: nested ranges are their own
                forward[event.name] += event.cpu_time_total / 1e3
        elif event.sequence_nr >= 0 and not event.name.startswith("autograd::"):
            stage = _stage_of(event)
            if stage is not None:
                stage_of_sequence.setdefault(event.sequence_nr, stage)
    for event in events:
        if event.name.startswith("autograd::engine::evaluate_function"):
            backward[stage_of_sequence.get(event.sequence_nr, "other")] += event.cpu_time_total / 1e3
        elif event.name == "optimizer":
            forward["optimizer"] += event.cpu_time_total / 1e3
    names = sorted(set(forward) | set(backward))
    return {name: {"forward_ms": forward.get(name, 0.0), "backward_ms": backward.get(name, 0.0)} for name in names}


def stage_flops(model: Any, batch: Any) -> dict[str, int]:
    """FLOPs of one training step (forward + backward) per stage module."""
    counter = FlopCounterMode(display=False)
    with counter:
        model.model_step(batch, "train").loss.backward()
    model.zero_grad(set_to_none=True)
    counts = counter.get_flop_counts()
    # the step calls each stage module itself, so the counter keys them by their class names
    return {
        stage: int(sum(counts.get(type(getattr(model, module)).__name__, {}).values()))
        for stage, module in STAGE_MODULES.items()
    }


def profile_preset(preset: str, args: argparse.Namespace, rate: float) -> dict[str, Any]:
    cfg = compose("train", [f"model={preset}", "scale=cpu", "data=synthetic", "experiment=bench_synthetic_seen_hour",
                            f"seed={args.seed}", "logger=none", "data.progress=false", "paths.run_dir=/tmp/step_profile"])
    torch.manual_seed(args.seed)
    datamodule, model = model_for_training(cfg)
    model.train()
    # the preset's own optimizer, as training builds it (fused Adam: one kernel for every parameter)
    optimizer = model.optimizer_factory(params=[p for p in model.parameters() if p.requires_grad])
    loader = iter(datamodule.train_dataloader())
    batches = [next(loader) for _ in range(args.warmup + args.repeats)]

    def step(batch: Any) -> None:
        optimizer.zero_grad(set_to_none=True)
        model.model_step(batch, "train").loss.backward()
        with record_function("optimizer"):
            optimizer.step()

    for batch in batches[: args.warmup]:
        step(batch)
    per_step: list[dict[str, dict[str, float]]] = []
    walls = []
    for batch in batches[args.warmup :]:
        start = time.perf_counter()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            step(batch)
        walls.append((time.perf_counter() - start) * 1e3)
        per_step.append(stage_times(list(prof.events())))
    names = sorted({name for times in per_step for name in times})
    stages = {
        name: {key: statistics.median(t.get(name, {}).get(key, 0.0) for t in per_step) for key in ("forward_ms", "backward_ms")}
        for name in names
    }
    flops = stage_flops(model, batches[-1])
    for name, count in flops.items():
        stages.setdefault(name, {"forward_ms": 0.0, "backward_ms": 0.0})
        stages[name]["flops"] = count
        stages[name]["floor_ms"] = count / rate * 1e3
    return {"preset": preset, "step_ms": statistics.median(walls), "stages": stages, "matmul_gflops": rate / 1e9}


def write_markdown(records: list[dict[str, Any]], path: Path) -> None:
    lines = ["# Where a training step goes", "",
             "Written by `benchmarks/step_profile.py` (its docstring says how the ranges and the floor are read). "
             "One record per preset and commit, oldest first: compare a stage between commits measured on the same "
             "CPU model, reading the float32 matrix-product rate measured beside it as how fast the machine ran "
             "then (a shared virtual machine's speed varies from run to run).", ""]
    for record in records:
        lines += [f"## {record['preset']} (commit {record['commit']}, {record['machine']})", "",
                  f"Median step {record['step_ms']:.0f} ms (profiled); float32 matrix products at "
                  f"{record['matmul_gflops']:.1f} GFLOP/s.", ""]
        rows = []
        for name, values in sorted(record["stages"].items(), key=lambda item: -(item[1]["forward_ms"] + item[1]["backward_ms"])):
            floor = values.get("floor_ms")
            rows.append([name, f"{values['forward_ms']:.1f}", f"{values['backward_ms']:.1f}",
                         "-" if floor is None else f"{floor:.1f}", "-" if "flops" not in values else f"{values['flops'] / 1e9:.2f}"])
        lines += [markdown_table(["stage", "forward ms", "backward ms", "FLOP floor ms", "GFLOP"], rows), "",
                  f"`{record['command']}`", ""]
    path.write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", nargs="+", default=["matr_baseline", "strict_ds"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder of step_profile.{json,md}")
    add_allow_dirty(parser)
    args = parser.parse_args(argv)
    commit = require_committed_code(args.allow_dirty, [args.out])
    torch.set_num_threads(args.threads)
    command = "python benchmarks/step_profile.py " + " ".join(sys.argv[1:] if argv is None else argv)
    records = []
    rate = matmul_rate(args.threads)
    for preset in args.presets:
        record = {**profile_preset(preset, args, rate), "commit": commit, "machine": machine_info(),
                  "command": command}
        records = append_record(args.out / "step_profile.json", record,
                                replaces=lambda r: r["preset"] == preset and r["commit"] == record["commit"])
        print(f"{preset}: step {record['step_ms']:.0f} ms")
    write_markdown(records, args.out / "step_profile.md")
    print((args.out / "step_profile.md").read_text())


if __name__ == "__main__":
    main()
