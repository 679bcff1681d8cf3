"""Per-segment work on both cores: an ordered map over a fork-based process pool.

Steps 5 and 7 handle the points one segment (or one message) at a time, independently, while
the parent reads the bag.  ``ordered_map(fn, items, context, workers)`` yields ``fn(context,
item)`` in the order of ``items`` with at most ``2 * workers`` items in flight (memory stays
bounded on a 10 GB bag).  ``context`` -- the read-only objects every item needs, such as the
dense pose grid -- reaches the workers by ``fork`` (copy-on-write, not pickled); only the items
and the results cross the process boundary.  Warnings raised in a worker are re-issued in the
parent (they name times and topics the user must see); an exception in a worker is raised in
the parent as it is.  ``workers <= 1``, or a platform without ``fork``, runs in-process.
"""
from __future__ import annotations

import multiprocessing as mp
import signal
import sys
import warnings
from collections import deque
from collections.abc import Callable, Generator, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

_CONTEXT: Any = None  # set in the parent before the pool forks; read by the workers


def _worker_init() -> None:
    """In each worker: Ctrl-C is the parent's to handle; die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _call(fn: Callable[[Any, Any], Any], item: Any) -> tuple[Any, list[tuple[str, type]]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(_CONTEXT, item)
    return out, [(str(w.message), w.category) for w in caught]


def _result(fut: Future) -> Any:
    out, caught = fut.result()
    for message, category in caught:
        warnings.warn(message, category, stacklevel=3)
    return out


def can_fork() -> bool:
    return "fork" in mp.get_all_start_methods()


def ordered_map(fn: Callable[[Any, Any], Any], items: Iterable[Any], context: Any,
                workers: int) -> Generator[Any, None, None]:
    """fn(context, item) for each item, in order; fn must be a module-level function."""
    global _CONTEXT
    if workers <= 1 or not can_fork():
        for item in items:
            yield fn(context, item)
        return
    if _CONTEXT is not None:
        raise RuntimeError("ordered_map is not re-entrant")
    _CONTEXT = context
    try:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"), initializer=_worker_init)
        pending: deque[Future] = deque()
        try:
            for item in items:
                pending.append(pool.submit(_call, fn, item))
                while len(pending) >= 2 * workers:
                    yield _result(pending.popleft())
            while pending:
                yield _result(pending.popleft())
        except BaseException:  # an error, Ctrl-C, or the consumer stopped: drop the queued items
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    finally:
        _CONTEXT = None
