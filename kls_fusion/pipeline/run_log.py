"""``OUT/process.log``: every line a run shows on the terminal, plus debug detail, time-stamped.

:class:`RunLog` is opened once the output folder is claimed.  Its :meth:`RunLog.line` is the run's
``log`` callback (the line goes to the terminal callback and to the file); while it is open,
whatever else is written to ``sys.stderr`` / ``sys.stdout`` (the summary, progress lines, warnings)
is copied into the file too (a progress bar's carriage-return updates keep their final state
only).  Debug detail only the file carries: the software and library versions, PROJ's data
directory and network setting, the command, the effective configuration, every ``DEBUG`` record
of the ``kls_fusion`` loggers, the report's sections at the end and the traceback of a failure.

Line format: ``2026-12-24T19:40:25.123Z INFO  text`` (UTC).
"""
from __future__ import annotations

import io
import logging
import platform
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO


def _stamp() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"


class _Tee(io.TextIOBase):
    """A text stream writing to ``stream`` and, line by line, to the run log."""

    def __init__(self, stream: TextIO, log: RunLog, level: str) -> None:
        self._stream = stream
        self._log = log
        self._level = level
        self._pending = ""

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        if not self._log.muted:
            self._pending += text
            *done, self._pending = self._pending.split("\n")
            for line in done:
                self._log.write(self._level, line.split("\r")[-1])
        return len(text) if n is None else n

    def flush(self) -> None:
        self._stream.flush()

    def isatty(self) -> bool:
        return bool(getattr(self._stream, "isatty", lambda: False)())

    def fileno(self) -> int:
        return self._stream.fileno()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return str(getattr(self._stream, "encoding", "utf-8"))

    def drain(self) -> None:
        if self._pending.strip():
            self._log.write(self._level, self._pending.split("\r")[-1])
        self._pending = ""


class _Handler(logging.Handler):
    def __init__(self, log: RunLog) -> None:
        super().__init__(logging.DEBUG)
        self._log = log

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._log.write(record.levelname, f"{record.name}: {record.getMessage()}")
        except Exception:  # a log record must never stop the run
            pass


class RunLog:
    """The run's log file (see the module doc); ``terminal`` receives every :meth:`line`."""

    def __init__(self, path: str | Path, terminal: Callable[[str], None]) -> None:
        self.path = Path(path)
        self.terminal = terminal
        self.muted = False
        self._fh: TextIO | None = open(self.path, "a", encoding="utf-8")
        self._streams = (sys.stdout, sys.stderr)
        self._tees = (_Tee(sys.stdout, self, "OUT"), _Tee(sys.stderr, self, "TERM"))
        sys.stdout, sys.stderr = self._tees  # type: ignore[assignment]
        self._handler = _Handler(self)
        self._logger = logging.getLogger("kls_fusion")
        self._old_level = self._logger.level
        self._logger.addHandler(self._handler)
        self._logger.setLevel(logging.DEBUG)

    # ------------------------------------------------------------------ writing

    def write(self, level: str, text: str) -> None:
        """One line (or several) into the file only."""
        if self._fh is None:
            return
        for part in str(text).splitlines() or [""]:
            self._fh.write(f"{_stamp()} {level:<5} {part}\n")
        self._fh.flush()

    def line(self, text: str) -> None:
        """A terminal line: to the terminal callback and to the file (once)."""
        self.write("INFO", text)
        self.muted = True
        try:
            self.terminal(text)
        finally:
            self.muted = False

    def debug(self, text: str) -> None:
        """Detail for the file only."""
        self.write("DEBUG", text)

    # ------------------------------------------------------------------ content

    def run_header(self, cfg: Any, command: str | None, bag: Path, out: Path) -> None:
        """Versions, PROJ setup, command and the effective configuration (debug lines)."""
        from kls_fusion.version import describe

        self.debug(f"kls_fusion {describe()}, Python {platform.python_version()} on {platform.platform()}")
        versions = []
        for name in ("numpy", "scipy", "pyproj", "laspy", "lazrs", "rosbags", "matplotlib"):
            try:
                mod = __import__(name)
                versions.append(f"{name} {getattr(mod, '__version__', '?')}")
            except ImportError:
                versions.append(f"{name} absent")
        self.debug("libraries: " + ", ".join(versions))
        try:
            import pyproj
            from pyproj.datadir import get_data_dir
            from pyproj.network import is_network_enabled

            self.debug(f"PROJ {pyproj.proj_version_str}, data directory {get_data_dir()}, network "
                       f"{'on' if is_network_enabled() else 'off'}")
        except Exception as exc:  # PROJ's setup is information only
            self.debug(f"PROJ setup unknown ({exc})")
        self.debug(f"command: {command if command is not None else ' '.join(sys.argv)}")
        self.debug(f"bag {bag}, output folder {out}")
        try:
            import tempfile

            from kls_fusion.config import dump_config

            with tempfile.TemporaryDirectory() as tmp:
                dump_config(cfg, Path(tmp) / "config.yaml")
                self.debug("effective configuration:\n" + (Path(tmp) / "config.yaml").read_text())
        except Exception as exc:  # the config is also in OUT/config.yaml
            self.debug(f"configuration not dumped ({exc})")

    def failed(self, exc: BaseException) -> None:
        """The traceback of a failed or interrupted run (debug lines)."""
        self.debug("run stopped by " + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))

    def close(self, report: dict[str, Any] | None = None) -> None:
        """Report sections as debug lines, then restore the streams and close the file."""
        if self._fh is None:
            return
        if report:
            import json

            for key in ("timings_s", "memory_mb", "cloud", "quality", "warnings", "notes"):
                if key in report:
                    self.debug(f"report {key}: {json.dumps(report[key], default=str)[:20000]}")
        for tee in self._tees:
            tee.drain()
        if sys.stdout is self._tees[0]:
            sys.stdout = self._streams[0]
        if sys.stderr is self._tees[1]:
            sys.stderr = self._streams[1]
        self._logger.removeHandler(self._handler)
        self._logger.setLevel(self._old_level)
        fh, self._fh = self._fh, None
        fh.close()
