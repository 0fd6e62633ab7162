"""The notebooks in ``notebooks/`` run top to bottom on the synthetic benchmark.

Each is executed in memory with nbclient in a ``python3`` kernel that runs this interpreter (a kernelspec
written into a temporary ``JUPYTER_PATH``, so neither the venv's own spec nor a user's ``python3`` spec
decides which Python runs it); the committed files carry no outputs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from dmm_align.paths import REPO_ROOT

NOTEBOOKS = REPO_ROOT / "notebooks"
NAMES = ("walkthrough.ipynb", "sweep_results.ipynb")
CELL_TIMEOUT_S = 120
KERNEL_NAME = "python3"

nbformat = pytest.importorskip("nbformat", reason="the test extra (pip install -e .[test]) installs nbformat")


def _read(name: str) -> Any:
    return nbformat.read(NOTEBOOKS / name, as_version=4)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_committed_without_outputs(name: str) -> None:
    notebook = _read(name)
    nbformat.validate(notebook)
    assert notebook.metadata.kernelspec.name == KERNEL_NAME
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    stripped = all(not cell.outputs and cell.execution_count is None for cell in code)
    assert stripped, f"{name}: commit it without outputs"
    assert "parameters" in code[0].metadata.get("tags", []), f"{name}: the first code cell is the parameters"


@pytest.fixture
def kernel_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A ``python3`` kernelspec for ``sys.executable`` first on JUPYTER_PATH; Jupyter's and IPython's
    runtime and config folders in ``tmp_path`` (no user profile or startup file runs in the kernel)."""
    jupyter = tmp_path / "jupyter"
    spec = jupyter / "kernels" / KERNEL_NAME
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (dmm-align tests)",
        "language": "python",
    }))
    monkeypatch.setenv("JUPYTER_PATH", str(jupyter))
    for variable, folder in (("JUPYTER_RUNTIME_DIR", "runtime"), ("JUPYTER_CONFIG_DIR", "config"),
                             ("IPYTHONDIR", "ipython")):
        monkeypatch.setenv(variable, str(tmp_path / folder))
    return tmp_path


def _execute(name: str, parameters: dict[str, Any] | None = None) -> Any:
    """The notebook executed in memory, with ``parameters`` set in a cell after its parameters cell (as
    papermill injects them). A failing cell raises ``CellExecutionError`` with its traceback."""
    from nbclient import NotebookClient

    notebook = _read(name)
    if parameters:
        tagged = [i for i, cell in enumerate(notebook.cells) if "parameters" in cell.metadata.get("tags", [])]
        source = "\n".join(f"{key} = {value!r}" for key, value in parameters.items())
        injected = nbformat.v4.new_code_cell(source, metadata={"tags": ["injected-parameters"]})
        notebook.cells.insert(tagged[0] + 1, injected)
    client = NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME,
                            resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    return notebook


def _outputs(notebook: Any, kind: str) -> list[str]:
    """The outputs of one MIME type (``image/png``, ``text/markdown``) or stream text (``stdout``)."""
    found = []
    for cell in notebook.cells:
        for output in cell.get("outputs", []):
            if kind == "stdout" and output.output_type == "stream" and output.name == "stdout":
                found.append(output.text)
            elif kind in output.get("data", {}):
                found.append(output.data[kind])
    return found


@pytest.mark.slow
def test_walkthrough_runs_one_pair_through_every_stage(kernel_env: Path) -> None:
    notebook = _execute("walkthrough.ipynb")
    text = "".join(_outputs(notebook, "stdout"))
    assert "round 1 (refined E)" in text  # the preset has a refinement round
    assert "refinement moved" in text
    # the pair, the patch pairs, E, the correspondences, the refined slice, Fig. 1, the geometric state
    assert len(_outputs(notebook, "image/png")) >= 7


@pytest.mark.slow
def test_sweep_results_renders_a_demo_sweep(kernel_env: Path) -> None:
    demo = kernel_env / "demo"
    notebook = _execute("sweep_results.ipynb", {"DEMO_DIR": str(demo), "RESAMPLES": 200})
    markdown = "\n".join(_outputs(notebook, "text/markdown"))
    assert "### Table 4" in markdown
    # every row of Table 4 found its oracle stand-in run (seed 0), none is missing
    for row in ("Strict doubly stochastic", "Partial DS + dustbin + geometry-aware diffusion"):
        assert f"| {row} | 0 |" in markdown
    assert "missing" not in markdown
    assert (demo / "sweep" / "t4_strict_ds" / "seed0" / "metrics.json").is_file()
    assert len(_outputs(notebook, "image/png")) >= 2  # the table's figure and the occlusion curve
