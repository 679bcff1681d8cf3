"""Quality control: findings of every step as pass / warn / fail checks with a reason in plain words.

A :class:`Check` is one finding ("gnss_imu.convergence: fail: stopped at max_iterations 20 with
the cost still falling 3 %/iteration").  Steps put theirs into their report dicts under
``"checks"`` (a list of :meth:`Check.to_dict`); :func:`verdict` folds any number of them into the
run's ``quality`` section (the worst status wins).  A run whose verdict is ``fail`` ends with
:data:`kls_fusion.errors.EXIT_QUALITY` unless the user accepts it explicitly.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

PASS, WARN, FAIL = "pass", "warn", "fail"
_RANK = {PASS: 0, WARN: 1, FAIL: 2}


@dataclass(frozen=True)
class Check:
    """One quality finding.

    name: dotted identifier, step first (``"kalman.gnss_rejections"``); status: pass | warn | fail;
    reason: a sentence a surveyor can act on, with the numbers and the limit it was judged by;
    value / limit: the measured figure and the threshold (optional, for tables and tests).
    """

    name: str
    status: str
    reason: str
    value: float | None = None
    limit: float | None = None

    def __post_init__(self) -> None:
        if self.status not in _RANK:
            raise ValueError(f"check {self.name}: status must be pass, warn or fail, got {self.status!r}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"check": self.name, "status": self.status, "reason": self.reason}
        if self.value is not None:
            out["value"] = float(self.value)
        if self.limit is not None:
            out["limit"] = float(self.limit)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Check:
        return cls(str(d["check"]), str(d["status"]), str(d["reason"]), d.get("value"), d.get("limit"))


def graded(name: str, value: float, warn_above: float, fail_above: float, what: str) -> Check:
    """A check of a figure against a warn and a fail threshold; ``what`` describes the figure in words
    (e.g. "normalized GNSS residual RMS"); the reason states value and limit."""
    if not value <= fail_above:  # NaN fails
        return Check(name, FAIL, f"{what} {value:.3g} above the limit {fail_above:.3g}", value, fail_above)
    if value > warn_above:
        return Check(name, WARN, f"{what} {value:.3g} above {warn_above:.3g}", value, warn_above)
    return Check(name, PASS, f"{what} {value:.3g} (limit {warn_above:.3g})", value, warn_above)


def worst(statuses: Iterable[str]) -> str:
    """The worst of pass / warn / fail (pass for none)."""
    return max(statuses, key=_RANK.__getitem__, default=PASS)


def verdict(checks: Iterable[Check]) -> dict[str, Any]:
    """The ``quality`` section: overall status, counts per status, the failed and warned reasons
    first, then every check."""
    items = list(checks)
    order = sorted(items, key=lambda c: -_RANK[c.status])
    return {
        "status": worst(c.status for c in items),
        "counts": {s: sum(c.status == s for c in items) for s in (PASS, WARN, FAIL)},
        "checks": [c.to_dict() for c in order],
    }


def format_verdict(quality: Mapping[str, Any], *, limit: int = 12) -> str:
    """Lines for the terminal summary: the verdict and the failed / warned checks with reasons."""
    counts = quality.get("counts", {})
    lines = [f"quality: {str(quality.get('status', PASS)).upper()} ({counts.get(FAIL, 0)} fail, "
             f"{counts.get(WARN, 0)} warn, {counts.get(PASS, 0)} pass)"]
    shown = [c for c in quality.get("checks", []) if c.get("status") != PASS][:limit]
    lines += [f"  {c['status']}: {c['check']}: {c['reason']}" for c in shown]
    return "\n".join(lines)
