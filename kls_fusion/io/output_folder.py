"""Output folders and final files: one run writes a folder at a time, no file is half-written under its name.

* :func:`make_folder` creates ``--out`` (and its parents); a path that is a file, lies below a
  file or is not writable is an :class:`~kls_fusion.errors.OutputError` naming it.
* :func:`lock_folder` takes an exclusive ``fcntl.flock`` on ``FOLDER/.kls_fusion.lock`` for as
  long as the run lives.  The kernel drops the lock when the process ends, however it ends (a
  killed run leaves no stale lock); the file records pid, host, command and start time so a
  second run into the folder is refused naming the first.  Forked children (the worker pool)
  close their copy of the descriptor at once, so only the run's own process holds the lock.
* :func:`atomic_output` yields a temporary sibling ``NAME.partial`` to write and renames it to
  ``NAME`` only when the block completes; on an error or an interrupt the partial file is
  removed.  A full disk (or any other ``OSError`` while writing) is an ``OutputError`` naming
  the file.  :func:`claim_folder` is the check of the simpler commands: a folder holding their
  outputs is refused unless ``--overwrite``, which removes those outputs first.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from kls_fusion.errors import OutputError

LOCK_NAME = ".kls_fusion.lock"
PARTIAL_SUFFIX = ".partial"

_HELD: set[int] = set()  # descriptors of the locks this process holds


def _close_inherited_locks() -> None:  # pragma: no cover - runs in forked children
    for fd in list(_HELD):
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_inherited_locks)


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def output_error(exc: OSError, path: str | Path, what: str = "cannot write") -> OutputError:
    """An OutputError naming ``path`` (a full disk says so)."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return OutputError(f"{what} {path}: the disk is full ({_reason(exc)}); free space and run again")
    return OutputError(f"{what} {path}: {_reason(exc)}")


def make_folder(path: str | Path, option: str = "--out") -> Path:
    """Create the folder ``path`` (and its parents); OutputError if it cannot be a writable folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} {path} is a file, not a folder; choose a folder")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{option} {path}: {parent} is a file, not a folder")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise output_error(exc, path, f"{option}: cannot create the folder") from exc
    if not os.access(path, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: the folder is not writable")
    return path


def check_file_target(path: str | Path, option: str = "--out") -> Path:
    """A file to be written at ``path``: its folder is created; OutputError if it cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{option} {path} is a folder; give a file name")
    make_folder(path.parent if str(path.parent) else Path("."), option=f"{option} {path}: folder")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{option} {path}: the file is not writable")
    return path


def run_identity(command: str | None = None) -> dict[str, Any]:
    """pid, host, command line and start time of this process (what a lock file records)."""
    if command is None:
        prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
        command = " ".join(["kls-fusion" if prog in ("__main__.py", "kls-fusion") else prog] + sys.argv[1:])
    return {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
            "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime()), "started_unix": time.time()}


def describe_identity(info: dict[str, Any]) -> str:
    """'pid 123 on host, started 2026-..., command: kls-fusion process ...'."""
    if not info:
        return "a process that left no details"
    return (f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}, "
            f"command: {info.get('command', '?')}")


class FolderLock:
    """The exclusive lock of one run on a folder (see :func:`lock_folder`)."""

    def __init__(self, folder: Path, fd: int, info: dict[str, Any]) -> None:
        self.folder = folder
        self.fd = fd
        self.info = info
        self._pid = os.getpid()  # a forked child closed its copy of fd already: it must not touch the number

    def release(self) -> None:
        if self.fd < 0 or os.getpid() != self._pid:
            return
        _HELD.discard(self.fd)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
        except OSError:
            pass
        self.fd = -1

    def __del__(self) -> None:  # a lock dropped without release() ends with its object
        self.release()

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def read_lock_info(folder: str | Path) -> dict[str, Any]:
    try:
        return dict(json.loads((Path(folder) / LOCK_NAME).read_text() or "{}"))
    except (OSError, ValueError, TypeError):
        return {}


def lock_folder(folder: str | Path, command: str | None = None) -> FolderLock:
    """Lock ``folder`` (which exists) for this process; OutputError naming the holder if another run has it."""
    folder = Path(folder)
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise output_error(exc, path, "cannot create the lock file") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise output_error(exc, path, "cannot lock") from exc
        raise OutputError(f"{folder} is being written by another run: {describe_identity(read_lock_info(folder))}; "
                          "wait for it to finish or choose another --out") from None
    info = run_identity(command)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
    except OSError as exc:
        os.close(fd)
        raise output_error(exc, path) from exc
    _HELD.add(fd)
    return FolderLock(folder, fd, info)


def partial_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


def remove_path(path: Path) -> None:
    """Remove a file, a symlink or a folder tree (no error if absent)."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise output_error(exc, path, "cannot remove") from exc


def commit(tmp: Path, path: Path) -> None:
    """Rename the finished ``tmp`` to ``path`` (a folder replaces an older folder of that name)."""
    try:
        if tmp.is_dir() and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except OSError as exc:
        raise output_error(exc, path) from exc


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """``with atomic_output(p) as tmp: write(tmp)``: ``p`` appears, complete, only when the block ends
    without an error; an error or an interrupt leaves neither ``p`` (new) nor the partial file."""
    path = Path(path)
    tmp = partial_path(path)
    remove_path(tmp)
    try:
        yield tmp
    except OSError as exc:
        remove_path_quietly(tmp)
        raise output_error(exc, path) from exc
    except BaseException:
        remove_path_quietly(tmp)
        raise
    commit(tmp, path)


def remove_path_quietly(path: Path) -> None:
    try:
        remove_path(path)
    except OutputError:
        pass


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def present(folder: Path, names: Iterable[str]) -> list[str]:
    """Those of ``names`` (and their partial files) that exist in ``folder``."""
    out = []
    for name in names:
        for n in (name, name + PARTIAL_SUFFIX):
            if (folder / n).exists() or (folder / n).is_symlink():
                out.append(n)
    return out


def claim_folder(path: str | Path, owned: Iterable[str], *, overwrite: bool, command: str | None = None,
                 option: str = "--out") -> FolderLock:
    """Create and lock the output folder of a command writing the files/folders ``owned``.

    A folder already holding any of them belongs to an earlier run: OutputError unless
    ``overwrite``, which removes them first.  Other files in the folder are left alone."""
    folder = make_folder(path, option)
    lock = lock_folder(folder, command)
    try:
        old = present(folder, owned)
        if old and not overwrite:
            raise OutputError(f"{option} {folder} holds the outputs of an earlier run ({', '.join(old[:6])}"
                              f"{', ...' if len(old) > 6 else ''}); pass --overwrite to replace them or choose "
                              "another folder")
        for name in old:
            remove_path(folder / name)
    except BaseException:
        lock.release()
        raise
    return lock
