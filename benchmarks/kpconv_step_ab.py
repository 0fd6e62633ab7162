"""The fused KPConv aggregation against the PyTorch path, whole training steps alternating in one process.

    python benchmarks/kpconv_step_ab.py [--presets matr_baseline partial_ds] [--pairs 60] [--threads 2]

On a shared machine whose speed moves by half within an hour, two runs made minutes apart cannot tell a 5 %
change from the machine's. Here one process trains a preset at ``scale=cpu`` on ``bench_synthetic_seen_hour``
(the loader in the step, the preset's own optimizer) and switches every KPConv of its point encoder between the
fused kernel and the PyTorch path (``KPConv.fused``) from one step to the next, so each pair of consecutive steps
(the PyTorch one first, then the fused one, each on its own batch) sees the same machine. Per preset it records
the median step time of each path, the median of the paired ratios fused / PyTorch with a 95 % bootstrap
interval over the pairs, into ``benchmarks/results/kpconv_step_ab.{json,md}`` (one record per preset and
commit). Both paths train the same model, so the ratio measures the step, not a training outcome.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    ROOT,
    add_allow_dirty,
    append_record,
    machine_info,
    markdown_table,
    model_for_training,
    require_committed_code,
)

OUT = ROOT / "benchmarks" / "results" / "kpconv_step_ab"
WARMUP_STEPS = 6


def ratio_interval(ratios: list[float], seed: int = 0, resamples: int = 2000) -> tuple[float, float]:
    """95 % bootstrap interval of the median of ``ratios`` (pairs resampled with replacement)."""
    values = np.asarray(ratios)
    draws = np.random.default_rng(seed).integers(0, len(values), size=(resamples, len(values)))
    medians = np.median(values[draws], axis=1)
    return float(np.quantile(medians, 0.025)), float(np.quantile(medians, 0.975))


def measure(preset: str, pairs: int, threads: int) -> dict[str, Any]:
    """Alternating training steps of ``preset``: the PyTorch and fused step times (ms) of ``pairs`` pairs."""
    import torch

    from dmm_align.config import compose
    from dmm_align.models.point import native
    from dmm_align.models.point.kpconv import KPConv

    if not native.native_available():
        raise SystemExit("error: the fused KPConv is not built here (no C compiler, or DMM_ALIGN_NATIVE=0): "
                         "nothing to compare")
    torch.set_num_threads(threads)
    cfg = compose("train", [f"model={preset}", "scale=cpu", "data=synthetic", "experiment=bench_synthetic_seen_hour",
                            "seed=0", "logger=none", "data.progress=false", "paths.run_dir=/tmp/kpconv_step_ab"])
    torch.manual_seed(0)
    datamodule, model = model_for_training(cfg)
    model.train()
    optimizer = model.optimizer_factory(params=[p for p in model.parameters() if p.requires_grad])
    convs = [module for module in model.modules() if isinstance(module, KPConv)]
    loader = iter(datamodule.train_dataloader())

    def step(fused: bool) -> float:
        nonlocal loader
        for conv in convs:
            conv.fused = fused
        start = time.perf_counter()
        try:
            batch = next(loader)
        except StopIteration:
            loader = iter(datamodule.train_dataloader())
            batch = next(loader)
        optimizer.zero_grad(set_to_none=True)
        model.model_step(batch, "train").loss.backward()
        optimizer.step()
        return (time.perf_counter() - start) * 1e3

    for index in range(WARMUP_STEPS):
        step(index % 2 == 1)
    times = [(step(False), step(True)) for _ in range(pairs)]
    return {"pytorch_ms": [a for a, _ in times], "fused_ms": [b for _, b in times], "kpconv_layers": len(convs)}


def summarize(preset: str, times: dict[str, Any], threads: int) -> dict[str, Any]:
    ratios = [fused / base for base, fused in zip(times["pytorch_ms"], times["fused_ms"])]
    low, high = ratio_interval(ratios)
    return {
        "preset": preset, "threads": threads, "pairs": len(ratios), **times,
        "pytorch_median_ms": statistics.median(times["pytorch_ms"]),
        "fused_median_ms": statistics.median(times["fused_ms"]),
        "ratio_median": statistics.median(ratios), "ratio_interval": [low, high],
    }


def markdown(records: list[dict[str, Any]]) -> str:
    rows = [[r["preset"], r["pairs"], f"{r['pytorch_median_ms']:.0f}", f"{r['fused_median_ms']:.0f}",
             f"{r['ratio_median']:.3f} [{r['ratio_interval'][0]:.3f}, {r['ratio_interval'][1]:.3f}]",
             r["git_commit"], r["machine"]] for r in records]
    return "\n".join([
        "# Fused KPConv against the PyTorch path, whole training steps",
        "",
        "Written by `benchmarks/kpconv_step_ab.py` (its docstring says how); do not edit. One process per preset "
        "alternates the two paths step by step (`scale=cpu`, `bench_synthetic_seen_hour`, the loader in the step, "
        "the preset's own optimizer); ratio: the median of the paired step-time ratios fused / PyTorch, with its "
        "95 % bootstrap interval over the pairs.",
        "",
        markdown_table(["preset", "pairs", "PyTorch ms (median)", "fused ms (median)", "fused / PyTorch [95 %]",
                        "commit", "machine"], rows),
        "",
        f"`{records[-1]['command']}`" if records else "",
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["matr_baseline", "partial_ds"])
    parser.add_argument("--pairs", type=int, default=60, help="step pairs per preset (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=OUT, help="record path without suffix (default: %(default)s)")
    add_allow_dirty(parser, "--out PATH")
    args = parser.parse_args(argv)
    if args.pairs < 2:
        parser.error(f"--pairs must be >= 2, got {args.pairs}")
    out: Path = args.out
    commit = require_committed_code(args.allow_dirty, [out.with_suffix(".json"), out.with_suffix(".md")], "--out PATH")
    command = " ".join(["python benchmarks/kpconv_step_ab.py", "--presets", *args.presets, "--pairs", str(args.pairs),
                        "--threads", str(args.threads)])
    for preset in args.presets:
        record = {**summarize(preset, measure(preset, args.pairs, args.threads), args.threads),
                  "git_commit": commit, "machine": machine_info(), "command": command}
        records = append_record(out.with_suffix(".json"), record, replaces=lambda r, rec=record: (
            r["preset"], r["git_commit"]) == (rec["preset"], rec["git_commit"]))
        out.with_suffix(".md").write_text(markdown(records))
        print(f"{preset}: PyTorch {record['pytorch_median_ms']:.0f} ms, fused {record['fused_median_ms']:.0f} ms, "
              f"fused / PyTorch {record['ratio_median']:.3f} {record['ratio_interval']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
