"""The terminal progress bar on a non-terminal stream: a line per 10 %, the last one once."""
from __future__ import annotations

import io
import itertools
from types import SimpleNamespace

import pytest

from kls_fusion.io import progress
from kls_fusion.io.progress import Progress


def test_a_line_every_ten_percent_and_one_final_line(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = itertools.count(0.0, 1.0)  # a second per reading: the redraw throttle (0.2 s) never holds
    monkeypatch.setattr(progress, "time", SimpleNamespace(perf_counter=lambda: float(next(clock))))
    out = io.StringIO()
    with Progress("step", total=1000, unit="pts", stream=out) as bar:
        for _ in range(100):
            bar.update(10)
    lines = out.getvalue().splitlines()
    assert [ln.split("%")[0].split()[-1] for ln in lines] == ["1.0"] + [f"{10 * k:.1f}" for k in range(1, 11)]
    assert all(ln.startswith("step ") and "pts/s" in ln and "eta" in ln for ln in lines)


def test_an_early_end_still_prints_the_final_state() -> None:
    out = io.StringIO()
    with Progress("step", total=1000, stream=out) as bar:
        bar.update(5)  # fewer items than announced (e.g. a bag's estimated count)
    lines = out.getvalue().splitlines()
    assert lines[-1].split("%")[0].split()[-1] == "100.0" and len(lines) == 2
