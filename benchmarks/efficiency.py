"""The efficiency report of one trained model: per-stage inference time, parameters, checkpoint size and peak
memory, for the training checkpoint and for its exported inference checkpoint (no training-only branches).

    python benchmarks/efficiency.py CKPT                  # 8 test pairs of the checkpoint's own data
    python benchmarks/efficiency.py CKPT --pairs 16 --threads 2

The exported checkpoint is what ``dmm-align export CKPT --out OUT.ckpt`` writes (the teacher's weights and
config dropped, no optimizer or trainer state); it is written to a temporary folder here. Each checkpoint is
measured in its own subprocess, so that the peak resident memory (``VmHWM``: loading, data and inference) is
its own. Per pair, one inference step ``model.model_step(batch, "test")`` runs under the CPU profiler and
each stage's time is the CPU time of the model's own ``dmm.<stage>`` ranges (:mod:`dmm_align.profiling`,
read as ``benchmarks/latency.py`` reads them; a stage that runs once per loop round is summed), after one
warm-up pair; the report gives medians over the pairs. ``dmm.pose`` is the protocol's RANSAC on the final
correspondences (its iteration count from the stored config). The teacher never runs in evaluation, so both
checkpoints should time alike; what the export removes shows in the parameters, the file and the memory.

Writes ``benchmarks/results/efficiency.{json,md}`` (one record per checkpoint path, replaced when measured
again); ``--out DIR`` writes elsewhere. A benchmark: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (
    ROOT,
    add_allow_dirty,
    append_record,
    machine_info,
    markdown_table,
    require_committed_code,
)

OUT_DIR = ROOT / "benchmarks" / "results"
MIB = 2**20


def export_to(ckpt: Path, out: Path) -> None:
    """Writes ``ckpt``'s inference checkpoint to ``out`` as ``dmm-align export`` does."""
    import torch

    from dmm_align.checkpoints import inference_checkpoint, read_checkpoint

    torch.save(inference_checkpoint(read_checkpoint(ckpt), ckpt), out)


def measure_worker(ckpt: Path, pairs: int, threads: int) -> dict[str, Any]:
    """In this process: the model of ``ckpt``, its parameters per stage, and the profiled inference steps on
    ``pairs`` + 1 test pairs of its own data (the first one a warm-up)."""
    import lightning as L
    import torch
    from hydra.utils import instantiate
    from latency import memory_status, parameter_counts, profiled_step
    from omegaconf import OmegaConf

    from dmm_align.checkpoints import read_checkpoint
    from dmm_align.tasks import load_model_from_checkpoint

    torch.set_num_threads(threads)
    model = load_model_from_checkpoint(ckpt)
    stored = read_checkpoint(ckpt)
    cfg = OmegaConf.create(model.run_config)
    cfg.data.max_pairs.test = pairs + 1
    L.seed_everything(int(cfg.get("seed", 0)), workers=True, verbose=False)
    datamodule = instantiate(cfg.data, _convert_="partial")
    datamodule.setup("test")
    steps: list[dict[str, float]] = []
    walls: list[float] = []
    with torch.no_grad():
        for index, batch in enumerate(datamodule.test_dataloader()):
            stages, wall, _ = profiled_step(model, batch)
            if index > 0:
                steps.append(stages)
                walls.append(wall)
    if not steps:
        raise SystemExit(f"{ckpt}: its data has fewer than 2 test pairs")

    names = list(dict.fromkeys(name for step in steps for name in step))  # step order (latency.STEP_STAGES)
    return {
        "checkpoint": str(ckpt),
        "size_mib": round(ckpt.stat().st_size / MIB, 2),
        "tensors": len(stored["state_dict"]),
        "keys": sorted(k for k in stored if k != "state_dict"),
        "parameters": parameter_counts(model),
        "teacher": type(model.teacher).__name__,
        "pairs": len(steps),
        "stage_ms": {name: round(statistics.median(step.get(name, 0.0) for step in steps), 2) for name in names},
        "step_s": round(statistics.median(walls), 3),
        "memory": memory_status(),
        "threads": threads,
        "machine": machine_info(),
    }


def measure(ckpt: Path, pairs: int, threads: int) -> dict[str, Any]:
    """:func:`measure_worker` in a fresh subprocess (its own peak memory)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    command = [sys.executable, __file__, "--worker", str(ckpt), "--pairs", str(pairs), "--threads", str(threads)]
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise SystemExit(f"measuring {ckpt} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _stage_label(name: str) -> str:
    return name.removeprefix("dmm.")


def markdown(records: list[dict[str, Any]]) -> str:
    lines = ["# Efficiency: per-stage inference time, parameters, checkpoint size, peak memory", ""]
    for record in records:
        training, exported = record["training"], record["exported"]
        lines += [
            f"## `{record['checkpoint']}`", "",
            (f"{training['machine']}; commit {record['git_commit']}; medians over {training['pairs']} test pairs "
             f"(after one warm-up pair) of the checkpoint's own data. `python benchmarks/efficiency.py "
             f"{record['checkpoint']} --pairs {training['pairs']} --threads {training['threads']}`"),
            "",
        ]
        rows = [
            ["checkpoint file (MiB)", f"{training['size_mib']:.1f}", f"{exported['size_mib']:.1f}"],
            ["tensors in the file", str(training["tensors"]), str(exported["tensors"])],
            ["other entries", ", ".join(training["keys"]), ", ".join(exported["keys"])],
            ["teacher", training["teacher"], exported["teacher"]],
            ["parameters, total", f"{training['parameters']['total']:,}", f"{exported['parameters']['total']:,}"],
        ]
        rows += [[f"parameters, {name}", f"{training['parameters'][name]:,}", f"{exported['parameters'][name]:,}"]
                 for name in training["parameters"] if name != "total" and training["parameters"][name]]
        rows += [["peak resident memory (MiB)", f"{training['memory']['peak_rss_mib']:.0f}",
                  f"{exported['memory']['peak_rss_mib']:.0f}"],
                 ["inference step (s, wall)", f"{training['step_s']:.2f}", f"{exported['step_s']:.2f}"]]
        # a stage that ran in neither is left out, but the teacher's row stays: it shows that it never runs
        stages = [name for name in training["stage_ms"]
                  if name == "dmm.teacher" or training["stage_ms"][name] or exported["stage_ms"].get(name)]
        rows += [[f"stage {_stage_label(name)} (ms, CPU)", f"{training['stage_ms'][name]:.1f}",
                  f"{exported['stage_ms'].get(name, 0.0):.1f}"] for name in stages]
        lines += [markdown_table(["", "training checkpoint", "exported (dmm-align export)"], rows), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("ckpt", type=Path, help="a trained dmm-align checkpoint (e.g. a run's last.ckpt)")
    parser.add_argument("--pairs", type=int, default=8, help="test pairs timed (after one warm-up pair)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each measuring process")
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="where efficiency.{json,md} go")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    add_allow_dirty(parser, "--out DIR")
    args = parser.parse_args(argv)
    if not args.ckpt.is_file():
        parser.error(f"{args.ckpt}: no such checkpoint")
    if args.pairs < 1:
        parser.error("--pairs must be at least 1")
    if args.worker:
        print(json.dumps(measure_worker(args.ckpt, args.pairs, args.threads)))
        return 0
    commit = require_committed_code(args.allow_dirty, [args.out / "efficiency.json"], "--out DIR")
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder:
        exported_path = Path(folder) / "exported.ckpt"
        export_to(args.ckpt, exported_path)
        training = measure(args.ckpt, args.pairs, args.threads)
        exported = measure(exported_path, args.pairs, args.threads)
    exported["checkpoint"] = "(exported, temporary)"
    record = {"checkpoint": str(args.ckpt), "git_commit": commit, "training": training, "exported": exported,
              "wall_s": round(time.perf_counter() - started, 1)}
    records = append_record(args.out / "efficiency.json", record, lambda r: r.get("checkpoint") == str(args.ckpt))
    (args.out / "efficiency.md").write_text(markdown(records))
    print(markdown([record]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
