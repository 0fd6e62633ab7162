"""Test-wide settings: offline logging into temporary folders, shared fixtures."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_TMP = Path(tempfile.mkdtemp(prefix="dmm-align-tests-"))
for key, sub in (("WANDB_DIR", "wandb"), ("WANDB_CACHE_DIR", "wandb-cache"), ("WANDB_CONFIG_DIR", "wandb-config"),
                 ("TORCHINDUCTOR_CACHE_DIR", "inductor"), ("MPLCONFIGDIR", "mpl")):
    os.environ.setdefault(key, str(_TMP / sub))
os.environ["WANDB_MODE"] = "offline"
os.environ.setdefault("WANDB_SILENT", "true")

from dmm_align.paths import REPO_ROOT  # noqa: E402

SHARED_SAMPLE = (REPO_ROOT / ".." / "shared" / "data" / "7scenes-redkitchen").resolve()


@pytest.fixture(scope="session")
def shared_sample() -> Path:
    """The shared real 7-Scenes sample; tests that use it skip when ../shared is absent."""
    if not (SHARED_SAMPLE / "frame-000000.pose.txt").is_file():
        pytest.skip(f"real sample not found at {SHARED_SAMPLE} (../shared/data/7scenes-redkitchen)")
    return SHARED_SAMPLE


def run_task(task: str, overrides: list[str], run_dir: Path) -> dict:
    """Composes the real config and runs ``train`` or ``eval`` in-process (no logger, no progress bars)."""
    from dmm_align.config import compose
    from dmm_align.tasks import evaluate, train

    cfg = compose(
        "train" if task == "train" else "eval",
        ["logger=none", f"paths.run_dir={run_dir}", "trainer.enable_progress_bar=false", "data.progress=false",
         *overrides],
    )
    return train(cfg) if task == "train" else evaluate(cfg)
