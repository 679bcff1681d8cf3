"""Per-segment work on both cores: an ordered map over a fork-based process pool.

Steps 5 and 7 handle the points one segment (or one message) at a time, independently, while
the parent reads the bag.  ``ordered_map(fn, items, context, workers)`` yields ``fn(context,
item)`` in the order of ``items`` with at most ``2 * workers`` items in flight (memory stays
bounded on a 10 GB bag).  ``context`` -- the read-only objects every item needs, such as the
dense pose grid -- reaches the workers by ``fork`` (copy-on-write, not pickled); only the items
and the results cross the process boundary.  Warnings raised in a worker are re-issued in the
parent (they name times and topics the user must see); an exception in a worker is raised in
the parent as it is.  ``workers <= 1``, or a platform without ``fork``, runs in-process.

When a Dask client is active (the process runs inside a task of ``kls-fusion campaign``, or a
``distributed.Client`` is the default client), the items become Dask tasks instead: the
context is scattered once to the cluster, at most ``2 * workers`` tasks (workers = the
cluster's worker count) are in flight, and a task on a lost worker is rescheduled by Dask.
Dask is never imported here: the Dask path is taken only where ``distributed`` is already
loaded, so ``process`` runs unchanged without the optional extra.
"""
from __future__ import annotations

import multiprocessing as mp
import signal
import sys
import warnings
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from typing import Any, Protocol, TypeVar, cast

C = TypeVar("C")
I = TypeVar("I")
O = TypeVar("O")
Caught = list[tuple[str, type[Warning]]]


class DaskFuture(Protocol):
    def result(self) -> tuple[object, Caught]: ...

    def cancel(self) -> object: ...


class DaskClient(Protocol):
    """The part of ``distributed.Client`` the map uses."""

    def scheduler_info(self) -> dict[str, dict[str, object]]: ...

    def scatter(self, data: object, broadcast: bool = ..., hash: bool = ...) -> object: ...

    def submit(self, fn: Callable[..., object], *args: object, pure: bool = ...) -> DaskFuture: ...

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
    return call_recording_warnings(fn, _CONTEXT, item)


def call_recording_warnings(fn: Callable[[C, I], O], context: C, item: I) -> tuple[O, Caught]:
    """(fn(context, item), [(warning message, category), ...]) -- a task's result and its warnings."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = fn(context, item)
    return out, [(str(w.message), w.category) for w in caught]


def _reissue(result: tuple[O, Caught]) -> O:
    out, caught = result
    for message, category in caught:
        warnings.warn(message, category, stacklevel=3)
    return out


def _result(fut: Future) -> Any:
    return _reissue(fut.result())


@contextmanager
def active_dask_client() -> Iterator[DaskClient | None]:
    """The Dask client to submit to, or None: inside a Dask task the worker's client (seceded
    from the worker's thread pool while the block runs), else the default client, if any.
    Returns None without importing anything when ``distributed`` is not loaded."""
    if "distributed" not in sys.modules:
        yield None
        return
    import distributed

    try:
        distributed.get_worker()
    except ValueError:
        try:
            client = distributed.get_client()
        except ValueError:
            yield None
            return
        yield cast(DaskClient, client)
        return
    with distributed.worker_client() as inner:
        yield cast(DaskClient, inner)


def _dask_map(client: DaskClient, fn: Callable[[C, I], object], items: Iterable[I],
              context: C) -> Generator[object, None, None]:
    """:func:`ordered_map` as Dask tasks on ``client`` (the context scattered once)."""
    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    shared = client.scatter(context, broadcast=True, hash=False)
    pending: deque[DaskFuture] = deque()
    try:
        for item in items:
            pending.append(client.submit(call_recording_warnings, fn, shared, item, pure=False))
            while len(pending) >= 2 * n_workers:
                yield _reissue(pending.popleft().result())
        while pending:
            yield _reissue(pending.popleft().result())
    finally:
        for fut in pending:
            fut.cancel()


def can_fork() -> bool:
    return "fork" in mp.get_all_start_methods()


def ordered_map(fn: Callable[[Any, Any], Any], items: Iterable[Any], context: Any,
                workers: int) -> Generator[Any, None, None]:
    """fn(context, item) for each item, in order; fn must be a module-level function."""
    global _CONTEXT
    with active_dask_client() as client:
        if client is not None:
            yield from _dask_map(client, fn, items, context)
            return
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
