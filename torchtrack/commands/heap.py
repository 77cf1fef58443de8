"""Keeping the process's memory flat over long runs.

Tracking allocates and frees many short-lived arrays of a few hundred kB to a few MB per
frame (masks, pyramid levels, rendered silhouettes, edge-search samples). glibc's malloc
raises its mmap threshold each time such a block is freed, after which blocks of that size
come from the heap instead and fragment it: a long ``track`` run's memory grows with no live
data growing. A fixed threshold stops that. It is fixed high (32 MB), not at glibc's 128 kB
start: with 128 kB every block above it is mapped and unmapped, each time faulting in fresh
zeroed pages, which slows a batch of hypotheses (the initialization's) down severalfold in
system time. The measurements: README, Performance.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers
_done = False


def steady_heap(threshold: int = 32 * 1024 * 1024) -> bool:
    """Serve blocks of ``threshold`` bytes and more by mmap, always, and keep up to twice that
    free at the heap's top instead of returning it at once (what glibc's own adjustment would
    set, which keeps the system time of the initialization's batches low). glibc only,
    elsewhere a no-op.
    -> whether it was applied. Idempotent; call once per process before tracking."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        _done = bool(libc is not None and hasattr(libc, "mallopt") and libc.mallopt(_M_MMAP_THRESHOLD, threshold)
                     and libc.mallopt(_M_TRIM_THRESHOLD, 2 * threshold))
    except OSError:
        _done = False
    if not _done:
        log.debug("steady_heap: no glibc mallopt here; leaving the allocator as it is")
    return _done
