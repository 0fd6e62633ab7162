"""Trains and tests the matcher presets on one budget and records the results.

    python benchmarks/train_matchers.py --dataset synthetic --budget bench_synthetic --seeds 0 1
    python benchmarks/train_matchers.py --dataset synthetic --budget bench_synthetic --presets matr_baseline --replace
    python benchmarks/train_matchers.py --tables-only

Each (dataset, budget, preset, seed) is one `dmm-align train` run in its own folder under
benchmarks/runs/; each learned run's checkpoint is then evaluated with a random fine stage (records
``<preset>+fine_chance``: chance on that run's own coarse stage). Its val and test metrics are appended to benchmarks/results/train_records.json (a run
already recorded is skipped, so the script can be resumed or extended over several sittings; ``--replace``
retrains and replaces it), and the tables in benchmarks/README.md are regenerated from all records. The budget is an experiment config
(conf/experiment/<budget>.yaml): steps, pair caps and RANSAC iterations, the same for every preset.

A run killed before it was recorded resumes from its last checkpoint when the script runs again; its
``wall_s`` sums its attempts, each killed one up to that checkpoint (``attempts.json`` in the run folder).

The code must be committed: the script refuses at the start otherwise, and skips a run whose code has
changed since (each run is a new process on the checkout as it is then). ``--allow-dirty --out DIR`` runs
on uncommitted code with the records, the tables and the run folders under DIR instead
(``DIR/train_records.json``, ``DIR/README.md``, ``DIR/runs/``), so that a later run on committed code
neither reads its records nor resumes its runs.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, RUNS, add_allow_dirty, git_commit, is_committed, is_record_path, machine_info, markdown_table,
    require_committed_code, training_run_dir, write_json,
)

ROOT = Path(__file__).resolve().parents[1]
# where the records, the tables and the run folders go; main() moves all three under --out
RECORDS = RESULTS / "train_records.json"
README = ROOT / "benchmarks" / "README.md"
RUNS_ROOT = RUNS
PRESETS = ["matr_baseline", "strict_ds", "partial_ds", "partial_ds_dustbin", "chance"]
METRICS = ("IR", "FMR", "RR", "PIR")
# what a record keeps of each further pose (metrics.json's extra_poses): the pose-dependent metrics
EXTRA_POSE_METRICS = ("RR", "RRE_deg", "RTE_m")
# suffix of the records of a learned run's checkpoint evaluated with a random fine stage
FINE_CHANCE = "+fine_chance"


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it (as records name run folders), else absolute."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def _launch_commit(allow_dirty: bool, what: str) -> str | None:
    """The commit the run ``what`` is about to start on; None, with a message, when the code has changed since
    the script started and the change is not committed (nor allowed): that run would start on code no record
    could name. Checked before every run because each is a new process on the checkout as it is then."""
    commit = git_commit()
    if is_committed(commit) or allow_dirty:
        return commit
    print(f"skipped {what}: the code has uncommitted changes since the start ({commit}); commit them and run "
          "the script again", flush=True)
    return None


def load_records() -> list[dict[str, Any]]:
    return json.loads(RECORDS.read_text()) if RECORDS.is_file() else []


def _key(record: dict[str, Any]) -> tuple:
    return (record["dataset"], record["budget"], record["preset"], record["seed"], record["split"])


def _fine_chance_key(record: dict[str, Any]) -> tuple:
    """The key of the fine-chance record of a training record's run."""
    return (record["dataset"], record["budget"], record["preset"] + FINE_CHANCE, record["seed"], record["split"])


_PR_SET_PDEATHSIG = 1  # prctl option: the signal a process gets when its parent dies


def die_with_parent() -> None:
    """Makes the calling (child) process receive SIGTERM when its parent dies (Linux; elsewhere a no-op).

    A killed sweep then stops its training runs instead of leaving them to train unrecorded beside the next
    sweep; their last checkpoints stay for the resume.
    """
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _run_logged(command: list[str], threads: int, log_path: Path) -> tuple[int, float]:
    """Runs a dmm-align command with ``threads`` torch threads, appending to ``log_path``; returns (exit code,
    wall s)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "WANDB_MODE": "offline"}
    log_path.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with log_path.open("a") as log:
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(command[1:])}\n")
        log.flush()
        result = subprocess.run(command, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                preexec_fn=die_with_parent)
    return result.returncode, time.perf_counter() - started


ATTEMPTS = "attempts.json"
"""A training run folder's log of its attempts: ``[{"started": epoch s, "counted_s": s}, ...]``."""


def begin_attempt(run_dir: Path, now: float | None = None) -> float:
    """Logs a new attempt of the run in ``run_dir``; returns the seconds that earlier attempts count.

    An earlier attempt that did not finish (the process was killed) counts up to its run's last checkpoint,
    where this attempt resumes; the steps after that checkpoint are trained again and counted again here.
    """
    now = time.time() if now is None else now
    path = run_dir / ATTEMPTS
    attempts = json.loads(path.read_text()) if path.is_file() else []
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    saved_at = checkpoint.stat().st_mtime if checkpoint.is_file() else None
    for attempt in attempts:
        if attempt.get("counted_s") is None:
            reached = saved_at is not None and saved_at > attempt["started"]
            attempt["counted_s"] = round(saved_at - attempt["started"], 1) if reached else 0.0
    attempts.append({"started": now, "counted_s": None})
    write_json(path, attempts)
    return sum(attempt["counted_s"] for attempt in attempts[:-1])


def end_attempt(run_dir: Path, wall: float) -> int:
    """Counts the last attempt of the run in ``run_dir`` with its whole ``wall``; returns the attempts so far."""
    path = run_dir / ATTEMPTS
    attempts = json.loads(path.read_text())
    attempts[-1]["counted_s"] = round(wall, 1)
    write_json(path, attempts)
    return len(attempts)


def _record(dataset: str, split: str, preset: str, seed: int, budget: str, steps: int, wall: float, commit: str,
            run_dir: Path, command: list[str], metrics: dict[str, Any]) -> dict[str, Any]:
    """One record of ``train_records.json`` from a run's metrics document; a document with further poses
    (``extra_poses``: the hinge's DPnP pose, ...) adds their overall numbers (:func:`extra_pose_numbers`), and
    one whose per-pair file exists (schema 2: ``pairs``, the test split) adds ``pairs_file``, its path relative
    to ``run_dir`` (``pairs.jsonl``; ``benchmarks/compare.py`` reads it to compare presets pair by pair)."""
    record = {
        "dataset": dataset, "split": split, "preset": preset, "seed": seed, "budget": budget,
        "steps": steps, "wall_s": round(wall, 1), "machine": machine_info(), "git_commit": commit,
        "run_dir": _shown(run_dir), "command": " ".join(command[1:]),
        **{m: metrics["overall"][m] for m in METRICS},
        "num_pairs": metrics["num_pairs"], "per_scene": metrics["per_scene"],
    }
    if metrics.get("extra_poses"):  # only then: the records of runs without further poses stay as they were
        record["extra_poses"] = extra_pose_numbers(metrics)
    pairs = metrics.get("pairs")
    if pairs and (run_dir / pairs).is_file():  # absent for val and for runs tested before pairs.jsonl existed
        record["pairs_file"] = str(pairs)
    return record


def extra_pose_numbers(metrics: dict[str, Any]) -> dict[str, dict[str, float | None]]:
    """``{key: {RR, RRE_deg, RTE_m}}``: the overall numbers of each further pose of a metrics document
    (``extra_poses`` of ``metrics.json``), empty without one."""
    return {
        key: {m: entry["overall"].get(m) for m in EXTRA_POSE_METRICS}
        for key, entry in (metrics.get("extra_poses") or {}).items()
    }


def run_one(dataset: str, budget: str, preset: str, seed: int, threads: int, extra: list[str],
            allow_dirty: bool = False) -> list[dict[str, Any]]:
    """Trains one preset (resuming an interrupted run in the same folder) and returns its records; none when
    the code is no longer committed (:func:`_launch_commit`)."""
    run_dir = training_run_dir(dataset, budget, preset, seed, RUNS_ROOT)
    command = [
        str(ROOT / ".venv" / "bin" / "dmm-align"), "train", f"data={dataset}", f"model={preset}", f"seed={seed}",
        f"experiment={budget}", "logger=csv", f"hydra.run.dir={run_dir}", "trainer.enable_progress_bar=false",
        "data.progress=false", *extra,
    ]
    commit = _launch_commit(allow_dirty, f"{preset} seed {seed}")
    if commit is None:
        return []
    earlier = begin_attempt(run_dir)
    returncode, wall = _run_logged(command, threads, run_dir / "benchmark.log")
    if returncode != 0:
        print(f"FAILED {preset} seed {seed} (exit {returncode}); see {run_dir / 'benchmark.log'}", flush=True)
        return []
    attempts = end_attempt(run_dir, wall)
    wall += earlier
    config = (run_dir / "config.yaml").read_text()
    steps = next((int(line.split(":")[1]) for line in config.splitlines() if line.strip().startswith("max_steps:")), -1)
    records = [
        _record(dataset, split, preset, seed, budget, steps, wall, commit, run_dir, command,
                json.loads((run_dir / name).read_text()))
        for split, name in (("val", "metrics_val.json"), ("test", "metrics.json"))
    ]
    resumed = f" ({attempts} attempts)" if attempts > 1 else ""
    print(f"done {dataset}/{budget} {preset} seed {seed} in {wall:.0f} s{resumed}: "
          + ", ".join(f"test {m} {records[1][m]}" for m in METRICS), flush=True)
    return records


def fine_chance_one(dataset: str, budget: str, preset: str, seed: int, steps: int, threads: int,
                    allow_dirty: bool = False) -> list[dict[str, Any]]:
    """Evaluates a trained run's checkpoint with a random fine stage (``fine_chance=true``) on val and test.

    Its records carry the preset ``<preset>+fine_chance``: chance on that run's own coarse stage, with the
    budget's extraction (the same cap, a random subset); ``steps`` are the trained run's.
    """
    run_dir = training_run_dir(dataset, budget, preset, seed, RUNS_ROOT)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    if not checkpoint.is_file():
        print(f"no checkpoint {_shown(checkpoint)}: {preset} seed {seed} has no fine chance", flush=True)
        return []
    records = []
    for split, name in (("val", "metrics_val.json"), ("test", "metrics.json")):
        out_dir = run_dir / "fine_chance" / split
        command = [
            str(ROOT / ".venv" / "bin" / "dmm-align"), "eval", f"ckpt_path={_shown(checkpoint)}",
            "fine_chance=true", f"split={split}", f"data={dataset}", f"model={preset}", f"seed={seed}",
            f"experiment={budget}", "logger=csv", f"hydra.run.dir={_shown(out_dir)}",
            "trainer.enable_progress_bar=false", "data.progress=false",
        ]
        commit = _launch_commit(allow_dirty, f"the fine chance of {preset} seed {seed} on {split}")
        if commit is None:
            return []
        returncode, wall = _run_logged(command, threads, out_dir / "benchmark.log")
        if returncode != 0:
            print(f"FAILED fine chance of {preset} seed {seed} on {split} (exit {returncode}); "
                  f"see {out_dir / 'benchmark.log'}", flush=True)
            return []
        records.append(_record(dataset, split, preset + FINE_CHANCE, seed, budget, steps, wall, commit, out_dir,
                               command, json.loads((out_dir / name).read_text())))
    print(f"done fine chance of {dataset}/{budget} {preset} seed {seed}: "
          + ", ".join(f"test {m} {records[1][m]}" for m in METRICS), flush=True)
    return records


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def _cell(values: list[float | None], show: Callable[[float | None], str] = _percent) -> str:
    """The mean over the known seeds, then each seed's value in parentheses ('-' where it has no run)."""
    known = [v for v in values if v is not None]
    if not known:
        return "-"
    return f"{show(sum(known) / len(known))} ({' / '.join(show(v) for v in values)})"


def _verdict(runs: dict[int, dict[str, Any]], baselines: dict[int, dict[str, Any] | None], preset: str) -> str:
    """'yes' when every seed's IR and FMR exceed 3x its baseline's, '-' when a baseline is missing."""
    if preset == "chance" or any(baselines[s] is None for s in runs):
        return "-"
    return "yes" if all(runs[s][m] > 3 * baselines[s][m] for s in runs for m in ("IR", "FMR")) else "no"


def _command_template(record: dict[str, Any]) -> str:
    """A record's command with its preset, seed and run folder as placeholders."""
    words = []
    for word in record["command"].split():
        key = word.split("=", 1)[0]
        if key in ("model", "seed"):
            word = f"{key}=<{'preset' if key == 'model' else key}>"
        elif key == "hydra.run.dir":
            word = f"hydra.run.dir=benchmarks/runs/{record['dataset']}/{record['budget']}/<preset>-s<seed>"
        words.append(word)
    return " ".join(words)


def _machines(records: list[dict[str, Any]]) -> str:
    """The machines a table's runs ran on, with how many of its runs (test records) each ran."""
    runs_on = Counter(r["machine"] for r in records if r["split"] == "test")
    if len(runs_on) == 1:
        return f"Machine: {next(iter(runs_on))}"
    return "Machines: " + "; ".join(f"{machine} ({count} run{'s' if count > 1 else ''})"
                                    for machine, count in sorted(runs_on.items()))


def tables(records: list[dict[str, Any]]) -> str:
    """The Markdown tables of every (dataset, budget), presets as rows, seeds aggregated."""
    sections = []
    groups = sorted({(r["dataset"], r["budget"]) for r in records})
    for dataset, budget in groups:
        rows_of = [r for r in records if r["dataset"] == dataset and r["budget"] == budget]
        seeds = sorted({r["seed"] for r in rows_of})
        commits = sorted({r["git_commit"] for r in rows_of})
        sample = rows_of[0]
        lines = [
            f"### {dataset}, budget `{budget}` ({sample['steps']} steps)",
            "",
            f"Metrics in percent, wall in seconds: mean over seeds {seeds} (per seed in parentheses). "
            f"Command of each run: `dmm-align {_command_template(sample)}` (each record in "
            f"`{_shown(RECORDS)}` has its own). {_machines(rows_of)}. "
            f"Code: commit{'s' if len(commits) > 1 else ''} {', '.join(commits)}.",
            "",
        ]
        chance = {(r["split"], r["seed"]): r for r in rows_of if r["preset"] == "chance"}
        fine_chance = {(r["preset"], r["split"], r["seed"]): r for r in rows_of if r["preset"].endswith(FINE_CHANCE)}
        has_fine_chance = bool(fine_chance)
        for split in ("val", "test"):
            of_split = [r for r in rows_of if r["split"] == split]
            if not of_split:
                continue
            headers = ["preset", *METRICS, "wall (s)", "> 3x chance IR & FMR, every seed"]
            if has_fine_chance:
                headers += ["fine chance IR / FMR", "> 3x fine chance, every seed"]
            table_rows = []
            for preset in [p for p in PRESETS if any(r["preset"] == p for r in rows_of)]:
                runs = {r["seed"]: r for r in rows_of if r["preset"] == preset and r["split"] == split}
                if not runs:
                    continue
                values = {m: [runs[s][m] if s in runs else None for s in seeds] for m in METRICS}
                walls = [runs[s]["wall_s"] if s in runs else None for s in seeds]
                row = [preset, *(_cell(values[m]) for m in METRICS), _cell(walls, _seconds),
                       _verdict(runs, {s: chance.get((split, s)) for s in runs}, preset)]
                if has_fine_chance:
                    own = {s: fine_chance.get((preset + FINE_CHANCE, split, s)) for s in runs}
                    row += [
                        " / ".join(_cell([own[s][m] if own.get(s) else None for s in seeds]) for m in ("IR", "FMR"))
                        if preset != "chance" else "-",
                        _verdict(runs, own, preset),
                    ]
                table_rows.append(row)
            lines += [f"**{split}** ({of_split[0]['num_pairs']} pairs)", "", markdown_table(headers, table_rows), ""]
        sections.append("\n".join(lines))
    return "\n".join(sections)


def _subsection(path: Path) -> str:
    """A generated Markdown file without its title, its sections demoted one level."""
    body = path.read_text().strip().split("\n", 1)[1].strip()
    return "\n".join("#" + line if line.startswith("## ") else line for line in body.splitlines())


def write_readme(records: list[dict[str, Any]]) -> None:
    text = [
        "# Benchmarks",
        "",
        "Generated by the scripts in this folder from the records in `results/`; do not edit by hand.",
        "",
        "## Matchers trained from scratch on one CPU budget",
        "",
        "`python benchmarks/train_matchers.py --dataset <dataset> --budget <experiment> --seeds 0 1` trains",
        "every preset on the budget of `conf/experiment/<experiment>.yaml` and appends the results.",
        "`chance` is the same pipeline (trained coarse stage) with a random point of the patch for every pixel;",
        "where a budget caps the correspondences per pair (`max_correspondences`), chance keeps a random subset",
        "of that size and the learned rows their most confident ones.",
        "`fine chance` is chance on a learned run's own coarse stage: its checkpoint evaluated with a random",
        "point of the patch per pixel (`dmm-align eval ckpt_path=... fine_chance=true`), the same extraction.",
        "The fine stage's loss also trains the shared encoders, so a learned run's coarse stage differs from",
        "the `chance` run's (trained with the coarse loss alone); fine chance isolates what the fine stage adds.",
        "The fine GT labels each pixel's nearest point (before commit fa59e34: mutual nearest neighbours only, as",
        "in the 300-step records). The `*_1000` and `*_hour` budgets also train the fine stage on patch pairs",
        "with overlap > 0.1 only and let a dustbin lower weights instead of vetoing rows; the `*_top100` and",
        "`*_hour` budgets extract with no weight threshold and keep each pair's 100 highest-weight correspondences.",
        "On redkitchen val and test are the same pairs (frames 425-599 of the sample); they differ only in the",
        "RANSAC iterations (the budget's validation setting vs the protocol's). On synthetic they are unseen rooms,",
        "except on `bench_synthetic_seen_hour`: the same four training rooms (the same training frames), val and",
        "test on other camera paths through the same part of each room (`seq-02`, `seq-03`), as 7-Scenes splits",
        "its scenes.",
        "`matr_baseline` also trains its fine features with 2D3D-MATR's own fine loss (`fine_desc`, a circle loss",
        "over GT correspondences sampled across the whole pair); its records before commit 6daed52 did not.",
        "Since commit 871f60b the `*_hour` budgets' cap ranks by fine score (`rank_by_score`), which changes only",
        "the Sinkhorn presets (mutual top-k and chance rank the same either way: `tests/test_matcher.py`); since",
        "commit b4e89e2 `partial_ds` weights its fine loss 0.05 (earlier records: 1); since commit 6bc82c0 its",
        "kernel has a learnable offset minus log(patch points), which starts every row below mass 1, and its",
        "fine loss weight is 1 again; since commit 1f460ed it weights its fine loss 0.25; since commit 0c7af28 it",
        "is partial transport with a learned total mass (no offset) and weights its fine loss 1; since commit",
        "b45dd3b the loss of a GT-unmatched row is log(1 + its demand), not -log(1 - its row sum).",
        "",
        tables(records) if records else "(no records yet)",
        "",
    ]
    sections = (
        ("Inference latency, memory and scaling", "latency.md"),
        ("Loss balance", "loss_balance.md"),
        ("Fine-stage learnability", "fine_learnability.md"),
        ("Loss jumps", "loss_jumps.md"),
        ("Extraction sweep", "extraction_sweep.md"),
        ("DPnP", "dpnp.md"),
        ("Training-step profile", "step_profile.md"),
        ("Table 5: the differentiable hinge (interim)", "table5.md"),
        ("Hinge diagnostics", "hinge_diagnostics.md"),
        ("Refinement cost", "refinement_cost.md"),
        ("Table 4: the matrix diffusion (interim)", "table4.md"),
        ("Refinement effect", "refinement_effect.md"),
    )
    for title, name in sections:
        path = RECORDS.parent / name  # the other scripts' tables, beside the records (their --out)
        if path.is_file():
            text += [f"## {title}", "", _subsection(path), ""]
    README.parent.mkdir(parents=True, exist_ok=True)  # a fresh --out folder
    README.write_text("\n".join(text))


def _store(new: list[dict[str, Any]]) -> None:
    """Adds records to the results file, replacing those with the same key.

    A new training record also drops its run's fine-chance record: that evaluated the replaced checkpoint.
    """
    keys = {_key(n) for n in new}
    keys |= {_fine_chance_key(n) for n in new if not n["preset"].endswith(FINE_CHANCE)}
    write_json(RECORDS, [r for r in load_records() if _key(r) not in keys] + new)


def _move_outputs(out: Path) -> None:
    """Puts the records, the tables and the run folders under ``out``: ``train_records.json``, ``README.md``
    and ``runs/`` (the run folders too, since a later run resumes a finished run folder without training)."""
    global RECORDS, README, RUNS_ROOT
    RECORDS, README, RUNS_ROOT = out / "train_records.json", out / "README.md", out / "runs"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="synthetic", help="data config option (synthetic, redkitchen, ...)")
    parser.add_argument("--budget", default="bench_synthetic", help="experiment config with the training budget")
    parser.add_argument("--presets", nargs="+", default=PRESETS, help="model presets to train")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--jobs", type=int, default=2, help="runs at once")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--tables-only", action="store_true",
                        help="only regenerate the tables (benchmarks/README.md)")
    parser.add_argument("--replace", action="store_true",
                        help="retrain runs already recorded (their run folders are deleted first) and replace their "
                             "records, e.g. after a change to a preset")
    parser.add_argument("--no-fine-chance", action="store_true",
                        help="skip evaluating each trained checkpoint with a random fine stage")
    parser.add_argument("--out", type=Path, default=None,
                        help="folder of the records (train_records.json), the tables (README.md) and the run "
                             "folders (runs/), instead of benchmarks/results, benchmarks/README.md and "
                             "benchmarks/runs")
    add_allow_dirty(parser)
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every run")
    args = parser.parse_args()
    if args.out is not None:
        _move_outputs(args.out.resolve())
    outputs = [RECORDS, README, RUNS_ROOT]
    require_committed_code(args.allow_dirty, outputs)
    # a run may start on uncommitted code only where its records stay out of the committed ones: with
    # --allow-dirty on code that was committed at the start, the outputs may still be benchmarks/results
    dirty_runs = args.allow_dirty and not any(is_record_path(path) for path in outputs)
    import torch

    torch.set_num_threads(args.threads)  # so machine_info() names the thread count every run gets
    records = load_records()
    if not args.tables_only:
        done = set() if args.replace else {_key(r) for r in records}
        todo = [(p, s) for s in args.seeds for p in args.presets
                if (args.dataset, args.budget, p, s, "test") not in done]
        if args.replace:
            for preset, seed in todo:
                run_dir = training_run_dir(args.dataset, args.budget, preset, seed, RUNS_ROOT)
                shutil.rmtree(run_dir, ignore_errors=True)
        print(f"{len(todo)} run(s) to do, {args.jobs} at a time", flush=True)
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_one, args.dataset, args.budget, p, s, args.threads, args.overrides,
                                   dirty_runs) for p, s in todo]
            for future in futures:
                _store(future.result())
        records = load_records()
        if not args.no_fine_chance:
            learned = [p for p in args.presets if p != "chance"]
            by_key = {_key(r): r for r in records}
            todo = [by_key[(args.dataset, args.budget, p, s, "test")] for s in args.seeds for p in learned
                    if (args.dataset, args.budget, p, s, "test") in by_key]
            todo = [trained for trained in todo if args.replace or _fine_chance_key(trained) not in by_key]
            print(f"{len(todo)} fine-chance evaluation(s) to do", flush=True)
            for trained in todo:
                _store(fine_chance_one(args.dataset, args.budget, trained["preset"], trained["seed"], trained["steps"],
                                       args.threads, dirty_runs))
        records = load_records()
    write_readme(records)
    print(f"wrote {_shown(README)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
