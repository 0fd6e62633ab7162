"""Named profiler ranges around the stages of the step.

Each stage of :meth:`dmm_align.models.module.RegistrationModule.model_step` runs inside
``stage_range(name)``, a ``torch.profiler.record_function`` range called ``dmm.<name>``: a profile of a
training or inference step (``torch.profiler.profile``) then reads per stage, with no second copy of the
step's order in the benchmarks. Outside a profiler the ranges cost a few microseconds each.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from torch.profiler import record_function

__all__ = ["STAGE_PREFIX", "stage_range"]

STAGE_PREFIX = "dmm."


def stage_range(name: str) -> AbstractContextManager:
    """A profiler range ``dmm.<name>`` around one stage."""
    return record_function(STAGE_PREFIX + name)
