"""``dmm_align.host_memory``: freed memory stays in the process, so reallocating it faults no pages in."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from dmm_align.host_memory import _glibc, retain_freed_memory

# three 24 MiB blocks allocated, touched and freed five times; the page faults of the last three rounds
_ROUNDS = """
import json, resource, sys
import numpy as np
if sys.argv[1] == "retain":
    from dmm_align.host_memory import retain_freed_memory
    assert retain_freed_memory()
faults = []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [np.ones(3 * 2**20) for _ in range(3)]
    del blocks
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps(faults[2:]))
"""


def _faults(mode: str) -> list[int]:
    done = subprocess.run([sys.executable, "-c", _ROUNDS, mode], capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


@pytest.mark.skipif(_glibc() is None, reason="the allocator settings are glibc's; elsewhere they do nothing")
def test_freed_memory_is_reused_instead_of_faulted_in_again() -> None:
    # by default the heap top is given back after each round and faulted in again at the next
    default, retained = _faults("default"), _faults("retain")
    assert min(default) > 100, default
    assert max(retained) < min(default) / 10, (retained, default)


def test_retain_freed_memory_reports_whether_it_took() -> None:
    assert retain_freed_memory() is (_glibc() is not None)
