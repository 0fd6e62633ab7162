"""The benchmark scripts refuse to record uncommitted code: ``benchmarks/_common.py``'s
``require_committed_code`` on a throw-away git repository, and its call at the start of every script that
writes records. Fast: git and file reads only, no model runs."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from dmm_align.paths import REPO_ROOT

# compare.py is not among the record writers: it writes only where --out says and names no commit.
NOT_A_RECORD_WRITER = {"benchmarks/_common.py", "benchmarks/compare.py"}


def _script(relative: str) -> ModuleType:
    """Imports a script as it runs: ``benchmarks/`` on ``sys.path`` (where ``_common`` lives)."""
    path = REPO_ROOT / relative
    spec = importlib.util.spec_from_file_location(f"{path.stem}_committed_code", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(REPO_ROOT / "benchmarks"))
    return module


@pytest.fixture(scope="module")
def common() -> ModuleType:
    return _script("benchmarks/_common.py")


def _git(root: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=root, check=True,
                   capture_output=True)


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A committed repository with code, a record file and a README: the layout the scripts write into."""
    (tmp_path / "benchmarks" / "results").mkdir(parents=True)
    (tmp_path / "benchmarks" / "results" / "records.json").write_text("[]")
    (tmp_path / "benchmarks" / "README.md").write_text("# tables\n")
    (tmp_path / "README.md").write_text("# readme\n")
    (tmp_path / "model.py").write_text("x = 1\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "init")
    return tmp_path


def test_committed_code_runs_and_changed_records_do_not_count(common: ModuleType, repo: Path) -> None:
    commit = common.require_committed_code(False, root=repo)
    assert re.fullmatch(r"[0-9a-f]{7,}", commit)
    # what the scripts themselves write between their runs is not code
    (repo / "benchmarks" / "results" / "records.json").write_text("[{}]")
    (repo / "benchmarks" / "README.md").write_text("# new tables\n")
    (repo / "README.md").write_text("# readme with a new block\n")
    (repo / "untracked.py").write_text("y = 1\n")
    assert common.modified_files(repo) == []
    assert common.require_committed_code(False, [repo / "benchmarks" / "results"], root=repo) == commit


def test_uncommitted_code_is_refused_naming_the_file(common: ModuleType, repo: Path) -> None:
    commit = common.require_committed_code(False, root=repo)
    (repo / "model.py").write_text("x = 2\n")
    (repo / "benchmarks" / "results" / "records.json").write_text("[{}]")
    with pytest.raises(SystemExit) as refused:
        common.require_committed_code(False, root=repo)
    message = str(refused.value)
    assert "model.py" in message and "--allow-dirty" in message and "commit them" in message
    assert "records.json" not in message  # a record is never what has to be committed
    # allowed: it runs, on a commit that says so, when its records go elsewhere
    assert common.require_committed_code(True, [repo / "scratch"], root=repo) == commit + "-dirty"
    for inside in (repo / "benchmarks" / "results", repo / "benchmarks" / "results" / "x.json", repo / "README.md"):
        with pytest.raises(SystemExit, match=rf"would write {re.escape(str(inside))}.*--out DIR"):
            common.require_committed_code(True, [inside], root=repo)


def test_staged_changes_count_as_uncommitted(common: ModuleType, repo: Path) -> None:
    (repo / "model.py").write_text("x = 3\n")
    _git(repo, "add", "model.py")
    assert [line.split()[-1] for line in common.modified_files(repo)] == ["model.py"]
    with pytest.raises(SystemExit, match="model.py"):
        common.require_committed_code(False, root=repo)


def test_outside_a_checkout_nothing_is_recorded_without_the_flag(common: ModuleType, tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="not a git checkout"):
        common.require_committed_code(False, root=tmp_path)
    assert common.require_committed_code(True, [tmp_path / "out"], root=tmp_path) == "unknown"


def _record_writers() -> list[str]:
    """The scripts that write records or name a commit: what the check has to guard."""
    scripts = [*sorted((REPO_ROOT / "benchmarks").glob("*.py")), REPO_ROOT / "scripts" / "register_testset.py"]
    return [str(path.relative_to(REPO_ROOT)) for path in scripts
            if re.search(r"\b(append_record|write_json|git_commit)\(", path.read_text())]


@pytest.mark.parametrize("script", _record_writers())
def test_every_record_writer_checks_the_commit_first(script: str) -> None:
    if script in NOT_A_RECORD_WRITER:
        pytest.skip(f"{script}: not checked here (see NOT_A_RECORD_WRITER)")
    text = (REPO_ROOT / script).read_text()
    assert "add_allow_dirty(parser" in text, f"{script} has no --allow-dirty"
    assert "require_committed_code(args.allow_dirty" in text, f"{script} does not check for uncommitted code"


def test_the_refusal_comes_before_any_work(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """loss_jumps.py on dirty code: refused before it looks for run folders or writes into --out."""
    module = _script("benchmarks/loss_jumps.py")
    common = sys.modules["_common"]  # the module the script's require_committed_code reads git from
    monkeypatch.setattr(common, "git_commit", lambda root=None: "abc1234-dirty")
    monkeypatch.setattr(common, "modified_files", lambda root=None: [" M dmm_align/models/module.py"])
    out = tmp_path / "out"
    monkeypatch.setattr(sys, "argv", ["loss_jumps.py", "--budget", "no_such_budget", "--out", str(out)])
    with pytest.raises(SystemExit, match=r"(?s)uncommitted changes.*dmm_align/models/module\.py"):
        module.main()
    assert not out.exists()
    # allowed, it gets past the check and fails on the missing runs instead, still without writing
    monkeypatch.setattr(sys, "argv", [*sys.argv, "--allow-dirty"])
    with pytest.raises(SystemExit, match="no run folders"):
        module.main()
    assert not out.exists()
    # allowed, but its records would land in benchmarks/results: refused, naming the way out
    monkeypatch.setattr(sys, "argv", ["loss_jumps.py", "--budget", "no_such_budget", "--allow-dirty"])
    with pytest.raises(SystemExit, match="--out DIR"):
        module.main()


def test_train_matchers_moves_records_tables_and_runs_under_out(tmp_path: Path) -> None:
    module = _script("benchmarks/train_matchers.py")
    module._move_outputs(tmp_path)
    assert (module.RECORDS, module.README, module.RUNS_ROOT) == (
        tmp_path / "train_records.json", tmp_path / "README.md", tmp_path / "runs")
    assert module.training_run_dir("synthetic", "b", "strict_ds", 0, module.RUNS_ROOT) == (
        tmp_path / "runs" / "synthetic" / "b" / "strict_ds-s0")
    # a record names a run folder outside the repository by its absolute path
    assert module._shown(tmp_path / "runs") == str(tmp_path / "runs")
    assert module._shown(REPO_ROOT / "benchmarks" / "runs") == "benchmarks/runs"
