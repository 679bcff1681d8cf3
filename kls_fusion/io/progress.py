"""Terminal progress for long steps: a bar with rate and ETA on stderr, plain lines when not a TTY."""
from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO


class Progress:
    """``with Progress("georeference", total=n, unit="pts") as bar: bar.update(k)``.

    Redraws at most 5 times a second; on a non-terminal stream prints a line every 10 %.
    """

    def __init__(self, label: str, total: float, unit: str = "", stream: TextIO | None = None,
                 enabled: bool = True) -> None:
        self.label = label
        self.total = max(float(total), 1e-12)
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.done = 0.0
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._last_decile = -1
        self._printed = -1.0  # progress of the last line printed (non-terminal streams)
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if et is None:
            self.done = self.total
            self._draw(final=True)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def update(self, amount: float) -> None:
        self.done = min(self.done + amount, self.total)
        now = time.perf_counter()
        if now - self._last >= 0.2:
            self._last = now
            self._draw()

    def _line(self) -> str:
        frac = self.done / self.total
        rate = self.done / max(self.elapsed, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        return (f"{self.label:<14} [{bar}] {100 * frac:5.1f}% {_si(rate)}{self.unit}/s "
                f"elapsed {self.elapsed:6.1f} s  eta {eta:6.1f} s")

    def _draw(self, final: bool = False) -> None:
        if not self.enabled:
            return
        if self._tty:
            self.stream.write("\r" + self._line() + ("\n" if final else ""))
            self.stream.flush()
            return
        decile = int(10 * self.done / self.total)
        if decile > self._last_decile or (final and self._printed != self.done):
            self._last_decile, self._printed = decile, self.done
            self.stream.write(self._line() + "\n")
            self.stream.flush()


def _si(x: float) -> str:
    for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= factor:
            return f"{x / factor:6.2f} {prefix}"
    return f"{x:6.2f} "
