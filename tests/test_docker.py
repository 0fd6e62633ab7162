"""The Dockerfile and the Makefile install through the same script."""

from __future__ import annotations

import re

from dmm_align.paths import REPO_ROOT


def test_dockerfile_and_makefile_share_the_install_script() -> None:
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    makefile = (REPO_ROOT / "Makefile").read_text()
    assert re.search(r"^RUN bash scripts/install\.sh", dockerfile, re.M)
    assert re.search(r"bash scripts/install\.sh \$\(CONSTRAINTS\)", makefile)
    assert "constraints/cpu.txt" in makefile
    assert re.search(r'^ENTRYPOINT \["dmm-align"\]', dockerfile, re.M)
    assert "WANDB_MODE=offline" in dockerfile


def test_cpu_constraints_pin_torch() -> None:
    lines = (REPO_ROOT / "constraints" / "cpu.txt").read_text().split()
    assert any(re.fullmatch(r"torch==\d+\.\d+\.\d+", line) for line in lines)


def test_ci_runs_the_readme_test_command() -> None:
    assert "make test" in (REPO_ROOT / ".ci" / "run").read_text()
    assert "make test" in (REPO_ROOT / "README.md").read_text()
