"""``dmm-align components``: the registered options of every component axis."""

from __future__ import annotations

import sys

from rich.console import Console
from rich.table import Table

from dmm_align.paths import CONF_DIR
from dmm_align.registry import all_axes

__all__ = ["print_components", "config_group_dir", "selector"]


def config_group_dir(axis: str):
    """The config group folder holding an axis's YAML options."""
    return CONF_DIR / "data" if axis == "dataset" else CONF_DIR / "model" / axis


# axes whose options sit below another stage's node: the override names the package as well
_NESTED = {"formulation": "model.fine.formulation"}


def selector(axis: str) -> str:
    """The command-line override that picks an option of ``axis`` (``<option>`` stands for its name).

    Example:
        >>> selector("hinge"), selector("formulation")
        ('model/hinge=<option>', 'model/formulation@model.fine.formulation=<option>')
    """
    if axis == "dataset":
        return "data=<option>"
    package = f"@{_NESTED[axis]}" if axis in _NESTED else ""
    return f"model/{axis}{package}=<option>"


def _summary(cls: type) -> str:
    doc = (cls.__doc__ or "").strip().splitlines()
    return doc[0] if doc else ""


def print_components(axis: str | None = None) -> int:
    """Prints one table per axis (option, class, summary); returns an exit code."""
    axes = all_axes()
    if axis is not None and axis not in axes:
        print(f"error: unknown axis {axis!r}; axes: {', '.join(axes)}", file=sys.stderr)
        return 2
    console = Console()
    for name, registry in axes.items():
        if axis is not None and name != axis:
            continue
        table = Table(title=f"{name}  (select with {selector(name)})", title_justify="left")
        table.add_column("option", style="bold")
        table.add_column("class", overflow="fold")
        table.add_column("what it does", overflow="fold")
        for option, cls in registry.items():
            table.add_row(option, f"{cls.__module__}.{cls.__qualname__}", _summary(cls))
        console.print(table)
    return 0
