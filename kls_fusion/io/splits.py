"""Recording splits: the lock a recorder holds on the split it writes, and unfinished-split detection.

The recorder creates ``SPLIT/recording.lock`` right after opening a split and holds an
exclusive ``fcntl.flock`` on it until the split is closed (metadata.yaml written); the
file holds the recorder's process id, host, command line and start time (JSON).  The
kernel releases the lock when the process ends, however it ends, so a recorder killed
with SIGKILL leaves the file but no held lock.  :func:`lock_holder` tells whether a
split is being written now; ``kls-fusion repair`` and ``kls-fusion info`` use it.

:func:`unfinished_reason` says why a bag looks unfinished (no metadata.yaml, an MCAP file
without its footer), for the hint to run ``kls-fusion repair``.
"""
from __future__ import annotations

import fcntl
import json
from pathlib import Path
from typing import IO, Any

from kls_fusion.errors import BagError
from kls_fusion.io.output_folder import run_identity

LOCK_NAME = "recording.lock"
MCAP_MAGIC = b"\x89MCAP0\r\n"


class SplitInUseError(BagError):
    """A recording split is being written by a running recorder (it holds the split's lock)."""


class SplitLock:
    """The exclusive lock of a split folder while a recorder writes it (see the module docstring)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fh: IO[str] | None = None

    def acquire(self) -> SplitLock:
        """Create the lock file and take the lock; SplitInUseError if another process holds it."""
        fh = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise SplitInUseError(describe_holder(self.folder, lock_holder(self.folder) or {})) from None
        fh.seek(0)
        fh.truncate()
        json.dump(run_identity(), fh)
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        """Remove the lock file and release the lock (idempotent)."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            try:
                self.path.unlink()
            except OSError:
                pass
            fh.close()  # closing the descriptor releases the flock

    @property
    def held(self) -> bool:
        return self._fh is not None


def lock_holder(folder: str | Path) -> dict[str, Any] | None:
    """Who holds the lock of split ``folder`` (its JSON fields, ``{}`` if unreadable); None if nobody."""
    path = Path(folder) / LOCK_NAME
    try:
        fh = open(path, encoding="utf-8")  # noqa: SIM115
    except OSError:
        return None
    with fh:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                data = json.loads(fh.read() or "{}")
            except ValueError:
                data = {}
            return data if isinstance(data, dict) else {}
        except OSError:
            return None
        fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
        return None


def describe_holder(folder: str | Path, holder: dict[str, Any]) -> str:
    """A sentence naming the recording process that holds ``folder``'s lock."""
    who = f"process {holder.get('pid', '?')}"
    if holder.get("command"):
        who += f" ({holder['command']})"
    if holder.get("host"):
        who += f" on {holder['host']}"
    if holder.get("started"):
        who += f", recording since {holder['started']}"
    return (f"{folder} is being recorded by {who}; it becomes a complete bag when the recorder closes the split "
            "(at its size or duration limit, or when the recorder stops)")


def check_not_recording(path: str | Path, doing: str = "") -> None:
    """SplitInUseError if ``path`` (a split folder, or a file in one) is being written by a recorder.

    ``doing`` starts the message (e.g. ``"cannot repair X"``)."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    holder = lock_holder(folder)
    if holder is not None:
        raise SplitInUseError((f"{doing}: " if doing else "") + describe_holder(folder, holder))


def _ends_with_footer(mcap: Path) -> bool:
    try:
        size = mcap.stat().st_size
        with open(mcap, "rb") as fh:
            if fh.read(8) != MCAP_MAGIC or size < 16:
                return False
            fh.seek(size - 8)
            return fh.read(8) == MCAP_MAGIC
    except OSError:
        return False


def unfinished_reason(path: str | Path) -> str | None:
    """Why the bag at ``path`` looks like an unfinished recording, or None if it does not.

    A rosbag2 folder with MCAP files but no metadata.yaml, or an MCAP file (bare or in the
    folder) that does not end with the MCAP footer magic (the writer did not close it).
    """
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            return None
        if not (p / "metadata.yaml").exists():
            return "it has MCAP files but no metadata.yaml (the writer did not close it)"
    elif p.suffix == ".mcap" and p.is_file():
        files = [p]
    else:
        return None
    for f in files:
        if not _ends_with_footer(f):
            return f"{f.name} does not end with the MCAP footer (truncated, or the writer did not close it)"
    return None
