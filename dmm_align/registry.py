"""A small name -> class registry per component axis.

Hydra builds objects from ``_target_``; the registry names and checks the options of each axis so that
errors, ``dmm-align components`` and the config-consistency test speak the same names.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TypeVar

__all__ = ["Registry", "AXES", "get_axis", "all_axes"]

T = TypeVar("T", bound=type)


class Registry:
    """Maps option names to classes for one axis.

    Example:
        >>> MATCHING = Registry("matching")
        >>> @MATCHING.register("identity")
        ... class Identity: ...
        >>> MATCHING.get("identity").__name__
        'Identity'
    """

    def __init__(self, axis: str) -> None:
        self.axis = axis
        self._classes: dict[str, type] = {}

    def register(self, name: str) -> Callable[[T], T]:
        def decorator(cls: T) -> T:
            if name in self._classes and self._classes[name] is not cls:
                raise KeyError(f"{self.axis}: option {name!r} is already registered to {self._classes[name].__qualname__}")
            self._classes[name] = cls
            cls.registry_name = name  # type: ignore[attr-defined]
            return cls

        return decorator

    def get(self, name: str) -> type:
        if name not in self._classes:
            raise KeyError(f"unknown {self.axis} option {name!r}; known options: {', '.join(sorted(self._classes))}")
        return self._classes[name]

    def names(self) -> list[str]:
        return sorted(self._classes)

    def items(self) -> Iterator[tuple[str, type]]:
        return iter(sorted(self._classes.items()))

    def __contains__(self, name: object) -> bool:
        return name in self._classes

    def __len__(self) -> int:
        return len(self._classes)


AXES: dict[str, Registry] = {
    axis: Registry(axis)
    for axis in (
        "image_backbone",
        "point_backbone",
        "coarse",
        "fine",
        "formulation",
        "extraction",
        "refinement",
        "hinge",
        "geometry",
        "teacher",
        "coupling",
        "pose_solver",
        "dataset",
    )
}


def get_axis(axis: str) -> Registry:
    if axis not in AXES:
        raise KeyError(f"unknown component axis {axis!r}; axes: {', '.join(AXES)}")
    return AXES[axis]


def all_axes() -> dict[str, Registry]:
    """Imports every component module so that all registrations have run, then returns the axes."""
    import dmm_align.components  # noqa: F401  (registration side effects)

    return AXES
