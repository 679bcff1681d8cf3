"""Process memory: the peak resident size so far, and handing freed heap back to the system.

glibc keeps memory that numpy, SciPy and CHOLMOD freed in its heap arenas (many small and
mid-sized blocks: the dense pose grid of a step, the sparse matrices of an adjustment) and
reuses it only for later allocations of fitting sizes; after step 6 a run holds gigabytes
that nothing uses, and the evaluation that follows (``process --truth``) allocates beside
them.  ``malloc_trim(0)`` returns the free pages of every arena.  Elsewhere than on glibc
both functions do what they can: ``release_freed_memory`` nothing, ``peak_rss_mb`` the
platform's ``ru_maxrss``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import resource
import sys
from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def _malloc_trim() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (e.g. musl)
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


def release_freed_memory() -> bool:
    """Return the heap's free pages to the system (glibc ``malloc_trim``); True if any were."""
    trim = _malloc_trim()
    return bool(trim(0)) if trim is not None else False


def peak_rss_mb(children: bool = False) -> float:
    """The peak resident set size of this process so far, in MB (10^6 bytes); ``children``: that
    of the largest finished child process (the worker pools of steps 5 and 7)."""
    peak = resource.getrusage(resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF).ru_maxrss
    return peak / 1e6 if sys.platform == "darwin" else peak * 1024 / 1e6  # bytes on macOS, KiB on Linux


def rss_mb() -> float:
    """The current resident set size of this process in MB (Linux /proc; else the peak)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()
    return pages * resource.getpagesize() / 1e6
