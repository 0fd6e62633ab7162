"""How a training or evaluation process's C allocator treats the memory it frees.

Every training step allocates and frees the same large buffers (activations, their gradients, scratch).
glibc's ``malloc`` serves a block above its mmap threshold by a fresh ``mmap`` and gives the free space at
the top of its heap back to the system once it exceeds the trim threshold; either way the next step faults
the same pages in again, zeroed, one 4 KiB page at a time. :func:`retain_freed_memory` raises both
thresholds, so freed memory stays in the process and the next step reuses it: the resident memory stays
near the run's peak instead of following each step. On other C libraries it does nothing.

What it saved (``benchmarks/notes/2026-12-25-sinkhorn-products-and-freed-memory.md``): 1 to 6 % of a
``matr_baseline`` training step (three pairs of 300-step runs side by side), thousands of page faults a
step fewer.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging

__all__ = ["retain_freed_memory"]

log = logging.getLogger(__name__)

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
# glibc's largest mmap threshold on 64-bit systems (HEAP_MAX_SIZE / 2): larger blocks are always mmapped
_MMAP_THRESHOLD = 32 * 2**20
# free memory kept at the top of the heap before any is given back, and the extra asked for when it grows
_TRIM_THRESHOLD = 2**30
_TOP_PAD = 64 * 2**20


def _glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (it exports ``gnu_get_libc_version``), else None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt") else None


@functools.cache
def retain_freed_memory() -> bool:
    """Keeps freed memory in the process for reuse (glibc ``mallopt``; once per process).

    Returns:
        Whether every setting took: False on a C library other than glibc, where nothing changes.
    """
    libc = _glibc()
    if libc is None:
        return False
    settings = {_M_MMAP_THRESHOLD: _MMAP_THRESHOLD, _M_TRIM_THRESHOLD: _TRIM_THRESHOLD, _M_TOP_PAD: _TOP_PAD}
    results = [libc.mallopt(ctypes.c_int(key), ctypes.c_int(value)) for key, value in settings.items()]
    taken = all(result == 1 for result in results)
    if not taken:
        log.warning("glibc mallopt refused a setting: freed memory goes back to the system as by default")
    return taken
