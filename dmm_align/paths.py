"""Where the repository lives, and how relative paths in configs are resolved."""

from __future__ import annotations

from pathlib import Path

__all__ = ["REPO_ROOT", "CONF_DIR", "ABLATIONS_DIR", "resolve_path"]

REPO_ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = REPO_ROOT / "conf"
ABLATIONS_DIR = REPO_ROOT / "ablations"


def resolve_path(path: str | Path | None) -> Path | None:
    """Absolute paths stay; relative paths in configs resolve from the repository root, not the
    working directory, so ``../shared/...`` means the same from every folder."""
    if path is None:
        return None
    path = Path(str(path)).expanduser()
    return path if path.is_absolute() else (REPO_ROOT / path).resolve()
