"""Trains and tests the matcher presets on one budget and records the results.

    python benchmarks/train_matchers.py --dataset synthetic --budget bench_synthetic --seeds 0 1
    python benchmarks/train_matchers.py --dataset synthetic --budget bench_synthetic --presets matr_baseline --replace
    python benchmarks/train_matchers.py --tables-only

Each (dataset, budget, preset, seed) is one ``dmm-align train model=<preset> seed=<seed> experiment=<budget>``
run in its own folder ``benchmarks/runs/<dataset>/<budget>/<preset>-s<seed>``; each learned run's checkpoint
is then evaluated with a random fine stage (records ``<preset>+fine_chance``: chance on that run's own coarse
stage). Its val and test metrics are appended to benchmarks/results/train_records.json (a run already recorded
is skipped, so the script can be resumed or extended over several sittings; ``--replace`` deletes its run
folder, retrains it and replaces its records), and the tables in benchmarks/README.md are regenerated from all
records. The budget is an experiment config (conf/experiment/<budget>.yaml): steps, pair caps and RANSAC
iterations, the same for every preset.

The runs not recorded yet are trained as one sweep (:func:`dmm_align.sweep.run_jobs`, the machinery of
``dmm-align sweep``): ``--jobs 1`` through Hydra's basic launcher, ``--jobs N`` through joblib (N at once),
``--threads`` torch threads each. The sweep folder is ``benchmarks/runs/<dataset>/<budget>`` (``plan.json``,
``sweep_status.json``, its lock: one script per budget at a time); each run folder gets ``sweep_job.json``
(the fingerprint of its composed config and the code version) and ``sweep.log`` (the run's output). A run
is recorded as soon as it ends. Running the script again:

- skips a recorded run (it is not trained again, whatever its folder holds, unless ``--replace``);
- records, without training, a run the sweep finished but the script did not record (killed meanwhile);
- resumes from its last checkpoint a run killed before it finished, on the same config and code;
- moves aside to ``<run folder>.stale-<UTC time>`` (kept, never deleted) and trains anew a run folder that
  is not recorded and whose config or code changed, or that has no ``sweep_job.json`` (a folder of this
  script from before it trained through the sweep: it names no code version; the script says so first).

A record's ``wall_s`` sums its run's attempts (``attempts`` in ``sweep_job.json``), each killed one up to the
checkpoint the next attempt resumed from.

The code must be committed: the script refuses at the start otherwise, and does not record a run that
trained on code changed since the start and not committed (the code version its ``sweep_job.json`` names;
the next call, on committed code, trains it anew). ``--allow-dirty --out DIR`` runs on uncommitted code with
the records, the tables and the run folders under DIR instead (``DIR/train_records.json``, ``DIR/README.md``,
``DIR/runs/``), so that a later run on committed code neither reads its records nor resumes its runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS, RUNS, add_allow_dirty, git_commit, is_committed, is_record_path, machine_info, markdown_table,
    require_committed_code, training_run_dir, write_json,
)

from dmm_align import sweep
from dmm_align.sweep import JobResult, SweepJob
from dmm_align.tasks import fit_seconds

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
# the environment of every run (the processes a run starts log offline, whatever logger an override picks)
RUN_ENV = {"WANDB_MODE": "offline"}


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


def _command_text(command: Sequence[str]) -> str:
    """A record's ``command``: the ``dmm-align`` words from the task on (``train ...``, ``eval ...``)."""
    words = list(command)
    start = next((i for i, word in enumerate(words) if word in ("train", "eval")), 1)
    return " ".join(words[start:])


def _record(dataset: str, split: str, preset: str, seed: int, budget: str, steps: int, wall: float, commit: str,
            run_dir: Path, command: list[str], metrics: dict[str, Any]) -> dict[str, Any]:
    """One record of ``train_records.json`` from a run's metrics document; a document with further poses
    (``extra_poses``: the hinge's DPnP pose, ...) adds their overall numbers (:func:`extra_pose_numbers`), and
    one whose per-pair file exists (schema 2: ``pairs``, the test split) adds ``pairs_file``, its path relative
    to ``run_dir`` (``pairs.jsonl``; ``benchmarks/compare.py`` reads it to compare presets pair by pair)."""
    record = {
        "dataset": dataset, "split": split, "preset": preset, "seed": seed, "budget": budget,
        "steps": steps, "wall_s": round(wall, 1), "machine": machine_info(), "git_commit": commit,
        "run_dir": _shown(run_dir), "command": _command_text(command),
        **{m: metrics["overall"][m] for m in METRICS},
        "num_pairs": metrics["num_pairs"], "per_scene": metrics["per_scene"],
    }
    train_seconds = fit_seconds(run_dir)
    if train_seconds is not None:  # the training part alone (the run's timing.json), without the final test
        record["train_s"] = train_seconds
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


def sweep_dir_of(dataset: str, budget: str) -> Path:
    """The sweep folder of a budget's trainings: ``<runs>/<dataset>/<budget>``, beside its run folders."""
    return RUNS_ROOT / dataset / budget


def plan_runs(dataset: str, budget: str, runs: Sequence[tuple[str, int]], extra: Sequence[str] = ()
              ) -> list[SweepJob]:
    """The sweep jobs of ``runs`` (``(preset, seed)``, in their order): ``dmm-align train data=<dataset>
    experiment=<budget> logger=csv <extra> model=<preset> seed=<seed>`` into
    ``<runs>/<dataset>/<budget>/<preset>-s<seed>`` (:func:`training_run_dir`).

    Raises:
        dmm_align.sweep.SweepError: an ``extra`` override the sweep sets per run (``model=``, ``seed=``, the
            run folder, ``hydra.*``) or one that sweeps several values.
    """
    overrides = [f"data={dataset}", f"experiment={budget}", "logger=csv", "trainer.enable_progress_bar=false",
                 "data.progress=false", *extra]
    return sweep.plan_jobs(list(runs), overrides,
                           lambda preset, seed: training_run_dir(dataset, budget, preset, seed, RUNS_ROOT),
                           group="model")


def _record_commit(trained_on: str, start_code: str, start_commit: str, dirty_runs: bool) -> str | None:
    """The ``git_commit`` of a run's records: ``start_commit`` (the checkout's commit when the script
    started) when the run trained on the code of the start (``trained_on``, the code version of its
    ``sweep_job.json``, is ``start_code``), else the commit it names; None when that code was not committed
    (and ``dirty_runs`` does not allow it): no record could name it."""
    if trained_on == start_code:
        return start_commit
    dirty = trained_on.endswith("-dirty")
    if dirty and not dirty_runs:
        return None
    return trained_on.removesuffix("-dirty")[:7] + ("-dirty" if dirty else "")


def run_records(job: SweepJob, dataset: str, budget: str, start_code: str, start_commit: str,
                dirty_runs: bool = False) -> list[dict[str, Any]]:
    """The val and test records of a job the sweep finished, from its run folder (``metrics_val.json``,
    ``metrics.json``, ``config.yaml``) and its ``sweep_job.json`` (the command, the code, the wall seconds
    over its attempts); none, with a message, when it trained on code no record could name
    (:func:`_record_commit`)."""
    run_dir, preset, seed = job.run_dir, job.row, job.seed
    job_record = sweep.read_job_record(run_dir) or {}
    trained_on = str(job_record.get("commit"))
    commit = _record_commit(trained_on, start_code, start_commit, dirty_runs)
    if commit is None:
        print(f"not recorded: {preset} seed {seed} trained on code with uncommitted changes ({trained_on}); "
              "commit them and run the script again (it trains the run anew)", flush=True)
        return []
    wall = job_record.get("total_wall_s", job_record.get("wall_s")) or 0.0
    command = job_record.get("command") or sweep.train_command(job)
    config = (run_dir / "config.yaml").read_text()
    steps = next((int(line.split(":")[1]) for line in config.splitlines() if line.strip().startswith("max_steps:")), -1)
    records = [
        _record(dataset, split, preset, seed, budget, steps, wall, commit, run_dir, command,
                json.loads((run_dir / name).read_text()))
        for split, name in (("val", "metrics_val.json"), ("test", "metrics.json"))
    ]
    attempts = len(job_record.get("attempts") or [])
    resumed = f" ({attempts} attempts)" if attempts > 1 else ""
    print(f"done {dataset}/{budget} {preset} seed {seed} in {wall:.0f} s{resumed}: "
          + ", ".join(f"test {m} {records[1][m]}" for m in METRICS), flush=True)
    return records


def _legacy_folders(jobs: Sequence[SweepJob]) -> list[Path]:
    """The jobs' run folders that hold files but no ``sweep_job.json``: trained by this script before it ran
    through the sweep (or by hand); the sweep moves them aside as stale."""
    return [job.run_dir for job in jobs if job.run_dir.is_dir() and any(job.run_dir.iterdir())
            and sweep.read_job_record(job.run_dir) is None]


def train_runs(jobs: Sequence[SweepJob], dataset: str, budget: str, parallel: int, threads: int,
               start_code: str, start_commit: str, dirty_runs: bool = False,
               store: Callable[[list[dict[str, Any]]], None] | None = None,
               poll_s: float = 10.0) -> list[JobResult]:
    """Trains ``jobs`` (:func:`plan_runs`) as one sweep (:func:`dmm_align.sweep.run_jobs`) and hands each
    finished run's records (:func:`run_records`) to ``store`` as soon as it ends.

    ``parallel`` runs at once: Hydra's basic launcher for one, joblib for more; ``threads`` torch threads
    each. A job the sweep finished earlier is not trained again (its records are made from its folder); a
    failed one is reported with its log (``sweep.log``) and recorded nowhere.

    Returns:
        Every job's outcome (:class:`dmm_align.sweep.JobResult`), in the jobs' order.
    """
    for folder in _legacy_folders(jobs):
        print(f"{_shown(folder)} has no {sweep.JOB_FILE} (a run folder of this script from before it trained "
              "through the sweep) and no record: it is moved aside to "
              f"{folder.name}{sweep.STALE_MARK}<UTC time> and trained anew", flush=True)

    def ended(job: SweepJob, result: JobResult) -> None:
        if result.status in ("done", "skipped"):
            records = run_records(job, dataset, budget, start_code, start_commit, dirty_runs)
            if store is not None and records:
                store(records)
            return
        code = "" if result.exit_code is None else f", exit {result.exit_code}"
        tail = "".join(f"\n    {line}" for line in (result.error_tail or "").splitlines()[-8:])
        log_path = job.run_dir / sweep.LOG_FILE
        print(f"FAILED {job.row} seed {job.seed} ({result.status}{code}); see {log_path}{tail}", flush=True)

    launcher = "basic" if parallel <= 1 else "joblib"
    about = {"script": "benchmarks/train_matchers.py", "dataset": dataset, "budget": budget}
    return sweep.run_jobs(jobs, sweep_dir_of(dataset, budget), launcher, max(1, parallel), threads,
                          about=about, cwd=ROOT, env=RUN_ENV, on_result=ended, poll_s=poll_s)


def fine_chance_command(dataset: str, budget: str, preset: str, seed: int, split: str, checkpoint: Path,
                        out_dir: Path) -> list[str]:
    """The ``dmm-align eval`` of a trained run's checkpoint with a random fine stage on ``split``."""
    return [
        sys.executable, "-m", "dmm_align.cli.main", "eval", f"ckpt_path={_shown(checkpoint)}",
        "fine_chance=true", f"split={split}", f"data={dataset}", f"model={preset}", f"seed={seed}",
        f"experiment={budget}", "logger=csv", f"hydra.run.dir={_shown(out_dir)}",
        "trainer.enable_progress_bar=false", "data.progress=false",
    ]


def _run_eval(command: list[str], threads: int, log_path: Path) -> tuple[int, float]:
    """Runs ``command`` (from the repository, :data:`RUN_ENV`) through :func:`dmm_align.sweep.run_process`,
    its output appended to ``log_path``; returns (exit code, wall s)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as log:
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {_command_text(command)}\n")
        return sweep.run_process(command, log, threads, cwd=ROOT, env=RUN_ENV)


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
        command = fine_chance_command(dataset, budget, preset, seed, split, checkpoint, out_dir)
        commit = _launch_commit(allow_dirty, f"the fine chance of {preset} seed {seed} on {split}")
        if commit is None:
            return []
        returncode, wall = _run_eval(command, threads, out_dir / "benchmark.log")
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
        "b45dd3b the loss of a GT-unmatched row is log(1 + its demand), not -log(1 - its row sum). Since commit",
        "e729a17 the `*_hour` budgets keep mutual matches only, up to 1000 per pair (the extraction rule chosen on",
        "the synthetic validation paths); their records before it kept 100 per pair.",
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
        ("Extraction rule", "extraction_rule.md"),
        ("make demo", "demo.md"),
        ("Test metrics against training steps", "rr_vs_steps.md"),
        ("What limits RR", "rr_limits.md"),
        ("Training time per step", "fit_time.md"),
        ("Fused KPConv against the PyTorch path", "kpconv_step_ab.md"),
        ("Generalization against the number of training rooms", "rooms_curve.md"),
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


def main(argv: Sequence[str] | None = None) -> int:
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
    args = parser.parse_args(argv)
    if args.jobs < 1 or args.threads < 1:
        parser.error("--jobs and --threads take an integer >= 1")
    if args.out is not None:
        _move_outputs(args.out.resolve())
    outputs = [RECORDS, README, RUNS_ROOT]
    start_commit = require_committed_code(args.allow_dirty, outputs)
    # a run may start on uncommitted code only where its records stay out of the committed ones: with
    # --allow-dirty on code that was committed at the start, the outputs may still be benchmarks/results
    dirty_runs = args.allow_dirty and not any(is_record_path(path) for path in outputs)
    import torch
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    if not logging.getLogger().handlers:  # the sweep's messages: which runs it skips, resumes, moves aside
        logging.basicConfig(level=logging.INFO, format="[sweep] %(message)s", stream=sys.stderr)
    torch.set_num_threads(args.threads)  # so machine_info() names the thread count every run gets
    records = load_records()
    if not args.tables_only:
        done = set() if args.replace else {_key(r) for r in records}
        todo = [(p, s) for s in args.seeds for p in args.presets
                if (args.dataset, args.budget, p, s, "test") not in done]
        try:
            jobs = plan_runs(args.dataset, args.budget, todo, args.overrides)
            for job in jobs:  # every config composes before a folder is deleted or a run starts
                sweep.job_fingerprint(job)
        except (ValueError, HydraException, OmegaConfBaseException) as error:
            parser.error(str(error))
        if args.replace:
            for job in jobs:
                shutil.rmtree(job.run_dir, ignore_errors=True)
        print(f"{len(todo)} run(s) to do, {args.jobs} at a time", flush=True)
        if jobs:
            train_runs(jobs, args.dataset, args.budget, args.jobs, args.threads, sweep.code_version(),
                       start_commit, dirty_runs, store=_store)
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
