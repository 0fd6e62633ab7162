"""``dmm-align sweep``: planning a table's rows x seeds, fingerprints, job statuses, stale folders, failures and
the launchers (basic and submitit_local with tiny real trainings, joblib with stand-in commands)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stage_inputs import TINY_SCALE

from dmm_align import sweep
from dmm_align.cli.main import main
from dmm_align.paths import REPO_ROOT
from dmm_align.sweep import (
    JobResult,
    JobState,
    SweepError,
    SweepJob,
    begin_attempt,
    code_version,
    inspect_job,
    job_config,
    job_fingerprint,
    job_status,
    plan_jobs,
    plan_sweep,
    run_jobs,
    run_sweep,
    set_aside,
    write_job_record,
)
from dmm_align.tables import TablesError, find_runs, load_table_spec, render_tables

CLI = [sys.executable, "-m", "dmm_align.cli.main"]
# one training step and one val / test pair at the tiny scale: a real run in about ten seconds on one thread
TINY = [*TINY_SCALE, "experiment=smoke_train", "trainer.max_steps=1", "data.max_pairs.val=1", "data.max_pairs.test=1",
        "test_ransac_iterations=100", "model.val_ransac_iterations=50", "logger=none"]
T4_ROWS = ["t4_strict_ds", "t4_partial_ds", "t4_partial_ds_dustbin", "full"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "WANDB_MODE": "offline"}


# ----------------------------------------------------------------------------------------------------------
# planning


def test_plan_is_the_tables_rows_times_seeds_with_their_overrides_and_run_folders(tmp_path: Path) -> None:
    jobs = plan_sweep("table4", [0, 1], ["data=synthetic", "experiment=smoke_train"], tmp_path)
    assert [(job.row, job.seed) for job in jobs] == [(row, seed) for row in T4_ROWS for seed in (0, 1)]
    for job in jobs:
        assert job.run_dir == tmp_path / job.row / f"seed{job.seed}"
        assert job.overrides == ("data=synthetic", "experiment=smoke_train", f"ablation={job.row}", f"seed={job.seed}",
                                 f"hydra.run.dir={job.run_dir}")
    spec_path = REPO_ROOT / "ablations" / "tables" / "table4.yaml"
    for same in (4, "4", str(spec_path), spec_path):
        assert plan_sweep(same, [0, 1], ["data=synthetic", "experiment=smoke_train"], tmp_path) == jobs
    only = plan_sweep("table4", [3], [], tmp_path, rows=["full"])
    assert [(job.row, job.seed) for job in only] == [("full", 3)]


def test_quoted_rows_are_left_out_with_a_reason(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level("INFO", logger="dmm_align.sweep")
    jobs = plan_sweep("table1", [0], [], tmp_path)
    assert [job.row for job in jobs] == ["matr", "full"]
    quoted = [row.name for row in load_table_spec(1).rows if row.quoted]
    for name in quoted:
        assert any(name in message and "quoted" in message for message in caplog.messages)


def test_unknown_tables_rows_and_overrides_the_sweep_sets_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(TablesError, match=r"unknown table 'table9'; tables: 1, 2, 3, 4, 5, 6"):
        plan_sweep("table9", [0], [], tmp_path)
    with pytest.raises(SweepError, match=r"rows \['t5_offset3d'\] are not rows of table 4.*t4_strict_ds"):
        plan_sweep("table4", [0], [], tmp_path, rows=["t5_offset3d"])
    for override, says in (("seed=3", "seeds=0,1"), ("ablation=full", "sets ablation"),
                           ("hydra.run.dir=x", "sets hydra.run.dir"), ("hydra/launcher=joblib", "launcher="),
                           ("trainer.max_steps=1,2", "sweeps several values")):
        with pytest.raises(SweepError, match=says):
            plan_sweep("table4", [0], [override], tmp_path)


def test_jobs_of_another_group_and_run_folders(tmp_path: Path) -> None:
    """plan_jobs: jobs that select model=<preset> (not ablation=<row>), run folders of the caller's layout."""
    jobs = plan_jobs([("strict_ds", 0), ("chance", 0), ("strict_ds", 1)], ["data=synthetic"],
                     lambda row, seed: tmp_path / f"{row}-s{seed}", group="model")
    assert [(job.row, job.seed, job.group) for job in jobs] == [
        ("strict_ds", 0, "model"), ("chance", 0, "model"), ("strict_ds", 1, "model")]
    first = jobs[0]
    assert first.run_dir == tmp_path / "strict_ds-s0" and first.name == "strict_ds/seed0"
    assert first.overrides == ("data=synthetic", "model=strict_ds", "seed=0",
                               f"hydra.run.dir={tmp_path / 'strict_ds-s0'}")
    assert job_config(first)["model"]["name"] == "strict_ds"
    # a table's jobs are the same jobs, of the ablation group
    (row,) = plan_sweep("table4", [0], ["data=synthetic"], tmp_path, rows=["full"])
    assert row == plan_jobs([("full", 0)], ["data=synthetic"], lambda r, s: tmp_path / r / f"seed{s}")[0]
    assert row.group == "ablation"
    with pytest.raises(SweepError, match=r"sets model per job \(one job per model option and seed"):
        plan_jobs([("strict_ds", 0)], ["model=chance"], lambda r, s: tmp_path, group="model")
    with pytest.raises(SweepError, match="sets seed per job"):
        plan_jobs([("strict_ds", 0)], ["seed=2"], lambda r, s: tmp_path, group="model")
    with pytest.raises(SweepError, match="twice: strict_ds seed 0"):
        plan_jobs([("strict_ds", 0), ("strict_ds", 0)], [], lambda r, s: tmp_path / r, group="model")


def test_the_command_line_help_dry_run_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    out = capsys.readouterr().out
    assert "dmm-align sweep table4 data=redkitchen experiment=bench_redkitchen_hour seeds=0,1 jobs=2" in out
    assert "submitit_slurm" in out and ".stale-" in out
    assert main([]) == 0 and "sweep" in capsys.readouterr().out

    sweep_dir = tmp_path / "sweep"
    assert main(["sweep", "table4", "rows=full", "seeds=0,1", "--dry-run", "jobs=2", f"sweep_dir={sweep_dir}",
                 "data=synthetic"]) == 0
    out = capsys.readouterr().out
    assert out.count("new (no run folder yet)") == 2
    assert f"train trainer.enable_progress_bar=false data.progress=false data=synthetic ablation=full seed=1 " \
           f"hydra.run.dir={sweep_dir / 'full' / 'seed1'}" in out
    assert "hydra/launcher=joblib" in out and "hydra.launcher.n_jobs=2" in out and "job=0,1 " in out
    assert not sweep_dir.exists()  # a dry run writes nothing

    assert main(["sweep", "table9", "--dry-run"]) == 2
    assert main(["sweep", "table4", "seed=1", "--dry-run"]) == 2
    assert main(["sweep", "table4", "jobs=2", "launcher=basic", "--dry-run"]) == 2
    assert main(["sweep", "table4", "launcher=pbs", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "tables: 1, 2, 3, 4, 5, 6" in err and "sets seed per job" in err and "launcher=joblib" in err
    assert "launchers: basic, joblib, submitit_local, submitit_slurm" in err


# ----------------------------------------------------------------------------------------------------------
# fingerprints and statuses


def test_the_fingerprint_follows_the_config_not_the_run_folder(tmp_path: Path) -> None:
    (job,) = plan_sweep("table4", [0], ["data=synthetic"], tmp_path / "a", rows=["t4_partial_ds"])
    (moved,) = plan_sweep("table4", [0], ["data=synthetic"], tmp_path / "b", rows=["t4_partial_ds"])
    (quiet,) = plan_sweep("table4", [0], ["data=synthetic", "trainer.enable_progress_bar=false"], tmp_path / "a",
                          rows=["t4_partial_ds"])
    (longer,) = plan_sweep("table4", [0], ["data=synthetic", "trainer.max_steps=7"], tmp_path / "a",
                           rows=["t4_partial_ds"])
    (seed1,) = plan_sweep("table4", [1], ["data=synthetic"], tmp_path / "a", rows=["t4_partial_ds"])
    print_ = job_fingerprint(job)
    assert len(print_) == 16 and job_fingerprint(job) == print_
    assert job_fingerprint(moved) == print_ and job_fingerprint(quiet) == print_  # where it runs, what it prints
    assert job_fingerprint(longer) != print_ and job_fingerprint(seed1) != print_
    assert job_config(job)["model"]["name"] == "t4_partial_ds"
    changes = sweep.config_changes(job_config(job), job_config(longer))
    assert changes.startswith("trainer.max_steps: ") and changes.endswith("-> 7")


def _record(job: SweepJob, **changes: object) -> None:
    write_job_record(job.run_dir, {"fingerprint": job_fingerprint(job), "commit": code_version(),
                                   "config": job_config(job), **changes})


def test_statuses_of_new_resumable_and_stale_folders_and_stale_is_moved_aside(tmp_path: Path) -> None:
    (job,) = plan_sweep("table4", [0], ["data=synthetic"], tmp_path, rows=["full"])
    assert inspect_job(job) == JobState("new", "no run folder yet")
    job.run_dir.mkdir(parents=True)
    assert job_status(job) == "new"  # an empty folder

    (job.run_dir / "config.yaml").write_text("model: {name: full}\n")  # a run not started by a sweep
    state = inspect_job(job)
    assert state.status == "stale" and "sweep_job.json" in state.reason

    _record(job)
    assert job_status(job) == "new"  # this job's folder before its first checkpoint: starts again there
    (job.run_dir / "checkpoints").mkdir()
    (job.run_dir / "checkpoints" / "last.ckpt").write_bytes(b"weights")
    assert job_status(job) == "resume"

    _record(job, commit="0000000")
    state = inspect_job(job)
    assert state.status == "stale" and "code 0000000" in state.reason
    (longer,) = plan_sweep("table4", [0], ["data=synthetic", "trainer.max_steps=7"], tmp_path, rows=["full"])
    _record(job)
    state = inspect_job(longer)
    assert state.status == "stale" and "trainer.max_steps" in state.reason and "7" in state.reason

    moved = set_aside(job.run_dir)
    assert moved.parent == job.run_dir.parent and moved.name.startswith("seed0.stale-")
    assert not job.run_dir.exists() and (moved / "checkpoints" / "last.ckpt").read_bytes() == b"weights"
    # `dmm-align tables` does not count the moved-aside run
    assert [run.folder for run in find_runs(tmp_path)] == []


def test_find_runs_skips_stale_folders(tmp_path: Path) -> None:
    for name in ("seed0", "seed0.stale-20260101T000000Z"):
        (tmp_path / "full" / name).mkdir(parents=True)
        (tmp_path / "full" / name / "config.yaml").write_text("model: {name: full}\nseed: 0\ndata: {name: x}\n")
    assert [run.folder.name for run in find_runs(tmp_path)] == ["seed0"]


def test_a_planned_job_records_its_failure_and_log_tail(tmp_path: Path) -> None:
    """run_planned_job with stand-in commands: one fails (exit 3), one succeeds; both are recorded."""
    plan = {"plan_id": "p1", "commit": "c1", "threads": 1, "parallel": 1, "cwd": str(tmp_path), "jobs": []}
    for index, (row, script) in enumerate((
        ("bad", "print('training...'); raise SystemExit('boom: the loss is NaN')"),
        ("good", ("import os, pathlib; print('threads', os.environ['OMP_NUM_THREADS']); "
                  f"pathlib.Path({str(tmp_path / 'good' / 'seed0')!r}, 'metrics.json').write_text('{{}}')")),
    )):
        plan["jobs"].append({"index": index, "row": row, "seed": 0, "run_dir": str(tmp_path / row / "seed0"),
                             "overrides": [], "command": [sys.executable, "-c", script], "fingerprint": "f",
                             "before": "new", "reason": "", "notes": [], "config": {}})
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan))
    assert sweep.run_planned_job(plan_path, 0) == 1
    assert sweep.run_planned_job(plan_path, 1) == 0
    bad = json.loads((tmp_path / "bad" / "seed0" / "sweep_job.json").read_text())
    assert bad["state"] == "failed" and bad["exit_code"] == 1 and "boom: the loss is NaN" in bad["error_tail"]
    assert bad["fingerprint"] == "f" and bad["commit"] == code_version() and bad["plan_id"] == "p1"
    assert (tmp_path / "bad" / "seed0" / "error.txt").read_text().strip().endswith("boom: the loss is NaN")
    good = json.loads((tmp_path / "good" / "seed0" / "sweep_job.json").read_text())
    assert good["state"] == "done" and good["exit_code"] == 0 and good["wall_s"] >= 0
    assert "threads 1" in (tmp_path / "good" / "seed0" / "sweep.log").read_text()
    assert not (tmp_path / "good" / "seed0" / "error.txt").exists()


def test_a_resumed_run_counts_each_killed_attempt_up_to_its_last_checkpoint(tmp_path: Path) -> None:
    checkpoint = tmp_path / "checkpoints" / "last.ckpt"
    attempts = begin_attempt([], checkpoint, now=1000.0)  # a fresh run
    assert attempts == [{"started": 1000.0, "counted_s": None}]
    checkpoint.parent.mkdir()
    checkpoint.write_text("")
    os.utime(checkpoint, (1060.0, 1060.0))
    # killed after its checkpoint at 1060 s; the second attempt resumes from that checkpoint
    attempts = begin_attempt(attempts, checkpoint, now=1200.0)
    # killed again before it saved one: it counts nothing, its steps are trained again
    attempts = begin_attempt(attempts, checkpoint, now=1300.0)
    assert [a["counted_s"] for a in attempts] == [60.0, 0.0, None]
    assert [a["started"] for a in attempts] == [1000.0, 1200.0, 1300.0]


def _stand_in_plan(tmp_path: Path, script: str) -> Path:
    run_dir = tmp_path / "run"
    plan = {"plan_id": "p2", "commit": "c1", "threads": 1, "parallel": 1, "cwd": str(tmp_path), "jobs": [
        {"index": 0, "row": "full", "seed": 0, "run_dir": str(run_dir), "overrides": [],
         "command": [sys.executable, "-c", script], "fingerprint": "f", "before": "resume", "reason": "",
         "notes": [], "config": {}}]}
    plan_path = tmp_path / "plan.json"
    plan_path.write_text(json.dumps(plan))
    return plan_path


def test_a_resumed_planned_job_sums_its_attempts(tmp_path: Path) -> None:
    """run_planned_job keeps the attempts of its folder's record (same fingerprint and code): the killed one
    counts up to the checkpoint it saved; total_wall_s adds this attempt's wall once it is done."""
    run_dir = tmp_path / "run"
    succeed = f"import pathlib; pathlib.Path({str(run_dir)!r}, 'metrics.json').write_text('{{}}')"
    plan_path = _stand_in_plan(tmp_path, succeed)
    (run_dir / "checkpoints").mkdir(parents=True)
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    checkpoint.write_bytes(b"weights")
    started = time.time() - 500
    os.utime(checkpoint, (started + 120, started + 120))
    killed = {"started": started, "counted_s": None}
    write_job_record(run_dir, {"fingerprint": "f", "commit": code_version(), "attempts": [killed]})
    assert sweep.run_planned_job(plan_path, 0) == 0
    record = json.loads((run_dir / "sweep_job.json").read_text())
    assert [a["counted_s"] for a in record["attempts"]] == [120.0, record["wall_s"]]
    assert record["total_wall_s"] == pytest.approx(120.0 + record["wall_s"], abs=0.11)

    # a record of another code version is not this run's past: its attempts do not count
    write_job_record(run_dir, {"fingerprint": "f", "commit": "0000000", "attempts": [killed]})
    assert sweep.run_planned_job(plan_path, 0) == 0
    record = json.loads((run_dir / "sweep_job.json").read_text())
    assert len(record["attempts"]) == 1 and record["total_wall_s"] == record["wall_s"]

    # a failed attempt is not counted yet: the next one counts it up to its checkpoint
    plan_path = _stand_in_plan(tmp_path, "raise SystemExit('boom')")
    assert sweep.run_planned_job(plan_path, 0) == 1
    record = json.loads((run_dir / "sweep_job.json").read_text())
    assert record["attempts"][-1]["counted_s"] is None and "total_wall_s" not in record


def test_run_jobs_reports_each_job_as_it_ends_and_skips_it_next_time(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """run_jobs with jobs of another group in run folders outside the sweep folder: on_result gets every
    outcome once, the status names what the caller said the jobs are; a second call skips the finished job
    (reported before any launch) and runs the failed one again."""

    def stand_in(job: SweepJob) -> list[str]:
        if job.seed == 1:
            return [sys.executable, "-c", "raise SystemExit('boom')"]
        script = (f"import pathlib; pathlib.Path({str(job.run_dir)!r}, 'metrics.json')"
                  f".write_text(pathlib.Path({str(metrics)!r}).read_text())")
        return [sys.executable, "-c", script]

    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps({"schema": 1, "split": "test", "pose_source": "ransac", "thresholds": {},
                                   "overall": {}, "per_scene": {}, "num_pairs": 0, "num_failed": 0}))
    monkeypatch.setattr(sweep, "train_command", stand_in)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    jobs = plan_jobs([("strict_ds", 0), ("strict_ds", 1)], ["data=synthetic"],
                     lambda row, seed: tmp_path / "runs" / f"{row}-s{seed}", group="model")
    seen: list[tuple[str, int, str]] = []

    def on_result(job: SweepJob, result: JobResult) -> None:
        assert (job.row, job.seed) == (result.row, result.seed)
        seen.append((job.row, job.seed, result.status))

    sweep_dir = tmp_path / "sweep"
    results = run_jobs(jobs, sweep_dir, about={"script": "x.py", "budget": "b"}, cwd=tmp_path,
                       on_result=on_result, poll_s=0.2)
    assert [(r.seed, r.status) for r in results] == [(0, "done"), (1, "failed")]
    assert sorted(seen) == [("strict_ds", 0, "done"), ("strict_ds", 1, "failed")]
    status = json.loads((sweep_dir / "sweep_status.json").read_text())
    assert (status["script"], status["budget"]) == ("x.py", "b") and "table" not in status
    assert json.loads((sweep_dir / "plan.json").read_text())["jobs"][0]["group"] == "model"
    assert not (sweep_dir / "strict_ds").exists()  # the run folders are the jobs' own

    seen.clear()
    commit = code_version()
    monkeypatch.setattr(sweep, "code_version", lambda: commit)
    results = run_jobs(jobs, sweep_dir, on_result=on_result, poll_s=0.2)
    assert [(r.seed, r.before, r.status) for r in results] == [(0, "finished", "skipped"), (1, "new", "failed")]
    assert seen == [("strict_ds", 0, "skipped"), ("strict_ds", 1, "failed")]


def test_joblib_runs_jobs_in_parallel_and_a_failure_does_not_stop_the_other(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The whole sweep (plan, launch through `dmm-align sweep-job -m hydra/launcher=joblib`, collect) with
    stand-in training commands: the first job fails, the second still runs; threads are the cores / 2."""

    def stand_in(job: SweepJob) -> list[str]:
        if job.seed == 0:
            return [sys.executable, "-c", "raise SystemExit('boom')"]
        return [sys.executable, "-c", ("import os, pathlib; print('threads', os.environ['OMP_NUM_THREADS']); "
                                       f"pathlib.Path({str(job.run_dir)!r}, 'metrics.json').write_text('{{}}')")]

    monkeypatch.setattr(sweep, "train_command", stand_in)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    sweep_dir = tmp_path / "sweep"
    jobs = plan_sweep("table4", [0, 1], ["data=synthetic"], sweep_dir, rows=["full"])
    results = run_sweep(jobs, sweep_dir, load_table_spec(4), launcher="joblib", parallel=2)
    assert [(r.seed, r.status, r.exit_code) for r in results] == [(0, "failed", 1), (1, "done", 0)]
    assert "boom" in results[0].error_tail
    status = json.loads((sweep_dir / "sweep_status.json").read_text())
    assert [job["status"] for job in status["jobs"]] == ["failed", "done"] and status["launcher"] == "joblib"
    assert f"threads {max(1, sweep.available_cores() // 2)}" in (jobs[1].run_dir / "sweep.log").read_text()


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie waits only to be reaped)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux only")
def test_a_killed_sweep_stops_its_training_run(tmp_path: Path) -> None:
    pid_file = tmp_path / "child.pid"
    script = (
        "import subprocess, sys\n"
        "from dmm_align.sweep import die_with_parent\n"
        "child = subprocess.Popen(['sleep', '60'], preexec_fn=die_with_parent)\n"
        f"open({str(pid_file)!r}, 'w').write(str(child.pid))\n"
        "child.wait()\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 30
    while not (pid_file.is_file() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    child_pid = int(pid_file.read_text())
    assert _running(child_pid)
    parent.kill()
    parent.wait()
    while _running(child_pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(child_pid), f"the run (pid {child_pid}) outlived its killed sweep"



# ----------------------------------------------------------------------------------------------------------
# real tiny trainings


def _sweep(*words: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, "sweep", "table4", "rows=t4_partial_ds", "threads=1", *words, *TINY],
                          check=False, capture_output=True, text=True, cwd=REPO_ROOT, env=ENV, timeout=300)


@pytest.mark.slow
def test_a_sweep_trains_a_row_records_a_failed_run_and_then_skips_what_finished(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sweep_dir = tmp_path / "sweep"
    broken, good = plan_sweep("table4", [0, 1], TINY, sweep_dir, rows=["t4_partial_ds"])
    # seed 0: this job's folder with a corrupt checkpoint: resumed from it, its training fails
    _record(broken)
    (broken.run_dir / "checkpoints").mkdir()
    (broken.run_dir / "checkpoints" / "last.ckpt").write_bytes(b"not a checkpoint")
    assert job_status(broken) == "resume" and job_status(good) == "new"

    result = _sweep("seeds=0,1", f"sweep_dir={sweep_dir}")
    assert result.returncode == 1, result.stdout + result.stderr
    assert "1 run(s) failed or did not finish" in result.stdout
    assert f"dmm-align tables {sweep_dir} --table 4" in result.stdout
    status = json.loads((sweep_dir / "sweep_status.json").read_text())
    (failed, done) = status["jobs"]
    assert failed["status"] == "failed" and failed["exit_code"] != 0 and failed["before"] == "resume"
    assert "UnpicklingError" in failed["error_tail"]  # the corrupt checkpoint's error
    assert done["status"] == "done" and done["exit_code"] == 0 and done["before"] == "new"
    # the code version the runs recorded (a commit by someone else meanwhile would make them stale)
    commit = json.loads((good.run_dir / "sweep_job.json").read_text())["commit"]
    assert inspect_job(good, commit=commit).status == "finished"
    assert inspect_job(broken, commit=commit).status == "resume"
    assert (good.run_dir / "metrics.json").is_file() and (good.run_dir / "sweep.log").is_file()
    assert "t4_partial_ds" in render_tables(sweep_dir, [4], resamples=0)

    record = json.loads((good.run_dir / "sweep_job.json").read_text())
    assert record["fingerprint"] == job_fingerprint(good) and record["threads"] == 1

    # run again (the same code version, whatever was committed meanwhile): the finished run is skipped
    monkeypatch.setattr(sweep, "code_version", lambda: commit)
    (again,) = run_sweep([good], sweep_dir, load_table_spec(4))
    assert (again.before, again.status) == ("finished", "skipped")


@pytest.mark.slow
def test_submitit_local_runs_a_tiny_job(tmp_path: Path) -> None:
    sweep_dir = tmp_path / "sweep"
    result = _sweep("seeds=0", "launcher=submitit_local", f"sweep_dir={sweep_dir}")
    assert result.returncode == 0, result.stdout + result.stderr
    status = json.loads((sweep_dir / "sweep_status.json").read_text())
    (job,) = status["jobs"]
    assert job["status"] == "done" and job["exit_code"] == 0 and status["launcher"] == "submitit_local"
    assert list((sweep_dir / ".hydra_jobs").glob("*/.submitit/*")), "submitit wrote no job folder"
    (planned,) = plan_sweep("table4", [0], TINY, sweep_dir, rows=["t4_partial_ds"])
    commit = json.loads((planned.run_dir / "sweep_job.json").read_text())["commit"]
    assert inspect_job(planned, commit=commit).status == "finished"
