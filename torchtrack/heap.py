"""Keeping the process's memory flat over long runs.

Tracking allocates and frees many short-lived arrays of a few hundred kB to a few MB per
frame (masks, pyramid levels, rendered silhouettes, edge-search samples). glibc's malloc
raises its mmap threshold each time such a block is freed, after which blocks of that size
come from the heap instead and fragment it: ``track`` of a 4-view synthetic walk grew from
356 MB at frame 100 to 765 MB at frame 600 with no live data growing. A fixed threshold
(what ``MALLOC_MMAP_THRESHOLD_=131072`` does) keeps it at 339 MB.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter number
_done = False


def steady_heap(threshold: int = 128 * 1024) -> bool:
    """Serve blocks of ``threshold`` bytes and more by mmap, always (glibc only; elsewhere a
    no-op). -> whether it was applied. Idempotent; call once per process before tracking."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        _done = bool(libc is not None and hasattr(libc, "mallopt") and libc.mallopt(_M_MMAP_THRESHOLD, threshold))
    except OSError:
        _done = False
    if not _done:
        log.debug("steady_heap: no glibc mallopt here; leaving the allocator as it is")
    return _done
