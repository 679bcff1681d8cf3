"""Rules that find time faults and bad stretches in a sensor stream, shared by ``process`` and the live path.

A stream is the header stamps of one topic in the bag's (log-time) order.  Faults
(:func:`find_time_faults`, the ``inputs`` section of the config):

``backward``    a stamp lies more than ``inputs.max_backward_s`` before the one before it (a
                sensor clock reset, two clocks mixed in one topic); smaller steps back are
                reordering, which the consumers sort out;
``clock_jump``  a stamp step exceeds the step of the bag's log time by more than
                ``inputs.clock_jump_s`` (the sensor clock jumped ahead; data were not lost;
                0 = off, for bags whose log times are not receive times);
``gap``         consecutive stamps more than the topic's ``inputs.max_gap.*_s`` apart (0 = no limit):
                a stretch without data that the estimators cannot bridge.

``process`` ends with :func:`time_fault_error` (a DataError naming the topic, the time from
the start and the absolute stamp, the size of the jump and how to proceed); the live path
resets its engine at a fault.  :class:`StampMonitor` applies the same rule to a stream that
arrives in pieces.  Isolated bad samples (non-finite readings, malformed messages) are
dropped and reported by their times (:func:`describe_dropped`); a topic that loses more than
``inputs.max_bad_fraction`` of its messages (and at least 10) is refused (:func:`check_bad_fraction`).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.config import Config, InputsConfig
from kls_fusion.errors import DataError
from kls_fusion.types import ImuSamples
from msg_adapters.common import SkippedMessage, format_stamp

NS = 1_000_000_000
FAULT_KINDS = ("backward", "clock_jump", "gap")


@dataclass(frozen=True)
class TimeFault:
    """One fault of a stream: between message ``index - 1`` (stamp ``t_before_ns``) and ``index``.

    kind: one of FAULT_KINDS; jump_s: the stamp step (negative for ``backward``); log_step_s:
    the log-time step there (None when log times were not given); limit_s: the limit exceeded;
    key: the config key of that limit.
    """

    topic: str
    kind: str
    index: int
    t_before_ns: int
    t_after_ns: int
    jump_s: float
    log_step_s: float | None
    limit_s: float
    key: str

    def describe(self, t0_ns: int | None = None) -> str:
        """One sentence: what happened, where (seconds from ``t0_ns`` and the absolute stamp)."""
        t0 = self.t_before_ns if t0_ns is None else int(t0_ns)
        at = (f"{(self.t_before_ns - t0) * 1e-9:.3f} s from the start (stamp {format_stamp(self.t_before_ns)}, "
              f"message {self.index - 1})")
        log = "" if self.log_step_s is None else f" while the bag's log time advanced {self.log_step_s:.3f} s"
        if self.kind == "backward":
            return (f"topic {self.topic}: header stamps jump back by {-self.jump_s:.3f} s at {at}: the next stamp is "
                    f"{format_stamp(self.t_after_ns)}{log} (more than {self.key} = {self.limit_s:g} s); "
                    "the sensor clock was reset or the topic mixes two clocks")
        if self.kind == "clock_jump":
            return (f"topic {self.topic}: header stamps jump ahead by {self.jump_s:.3f} s at {at} to "
                    f"{format_stamp(self.t_after_ns)}{log}: the sensor clock jumped (more than {self.key} = "
                    f"{self.limit_s:g} s beyond the log time)")
        return (f"topic {self.topic}: no data for {self.jump_s:.3f} s after {at} until stamp "
                f"{format_stamp(self.t_after_ns)}{log} (more than {self.key} = {self.limit_s:g} s)")

    def to_dict(self, t0_ns: int | None = None) -> dict[str, Any]:
        t0 = self.t_before_ns if t0_ns is None else int(t0_ns)
        return {"topic": self.topic, "kind": self.kind, "index": self.index,
                "t_s": (self.t_before_ns - t0) * 1e-9, "stamp": format_stamp(self.t_before_ns),
                "next_stamp": format_stamp(self.t_after_ns), "jump_s": self.jump_s,
                "log_step_s": self.log_step_s, "limit_s": self.limit_s, "key": self.key}


def gap_limit(cfg: Config, kind: str) -> tuple[float, str]:
    """(max gap s, config key) for a stream ``kind`` in imu | gnss | encoder | points."""
    gaps = cfg.inputs.max_gap
    limits = {"imu": gaps.imu_s, "gnss": gaps.gnss_s, "encoder": gaps.encoder_s, "points": gaps.points_s}
    return float(limits[kind]), f"inputs.max_gap.{kind}_s"


def find_time_faults(
    t_ns: np.ndarray,
    *,
    topic: str,
    max_gap_s: float = 0.0,
    gap_key: str = "max_gap_s",
    log_ns: np.ndarray | None = None,
    inputs: InputsConfig | None = None,
    first_index: int = 0,
    t_prev_ns: int | None = None,
    log_prev_ns: int | None = None,
) -> list[TimeFault]:
    """The time faults of one stream, in order (see the module docstring).

    t_ns: (n,) int64 header stamps in bag order; log_ns: (n,) int64 log times of the same
    messages (enables ``clock_jump``); max_gap_s: the topic's gap limit (0 = none), named
    ``gap_key`` in the messages; inputs: the limits (default :class:`InputsConfig`);
    first_index: index of ``t_ns[0]`` in the topic; t_prev_ns / log_prev_ns: the stamp and
    log time of the message before ``t_ns[0]`` (streams checked in pieces).  Vectorized.
    """
    lim = inputs if inputs is not None else InputsConfig()
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    log = None if log_ns is None else np.asarray(log_ns, dtype=np.int64).reshape(-1)
    if log is not None and log.shape != t.shape:
        raise ValueError(f"log_ns has shape {log.shape}, t_ns {t.shape}")
    offset = first_index
    if t_prev_ns is not None:
        t = np.concatenate([[np.int64(t_prev_ns)], t])
        if log is not None:
            log = np.concatenate([[np.int64(t_prev_ns if log_prev_ns is None else log_prev_ns)], log])
        offset -= 1
    if t.size < 2:
        return []
    dt = np.diff(t)
    dlog = None if log is None else np.diff(log)
    back = dt < -int(round(lim.max_backward_s * NS))
    jump = np.zeros_like(back)
    if dlog is not None and lim.clock_jump_s > 0:
        jump = (dt - dlog) > int(round(lim.clock_jump_s * NS))
    gap = np.zeros_like(back)
    if max_gap_s > 0:
        gap = (dt > int(round(max_gap_s * NS))) & ~jump
    faults = []
    for k in np.flatnonzero(back | jump | gap).tolist():
        kind, limit, key = (("backward", lim.max_backward_s, "inputs.max_backward_s") if back[k] else
                            ("clock_jump", lim.clock_jump_s, "inputs.clock_jump_s") if jump[k] else
                            ("gap", max_gap_s, gap_key))
        faults.append(TimeFault(topic=topic, kind=kind, index=offset + k + 1, t_before_ns=int(t[k]),
                                t_after_ns=int(t[k + 1]), jump_s=float(dt[k]) * 1e-9,
                                log_step_s=None if dlog is None else float(dlog[k]) * 1e-9,
                                limit_s=float(limit), key=key))
    return faults


def stream_faults(
    t_ns: np.ndarray, cfg: Config, kind: str, topic: str, log_ns: np.ndarray | None = None
) -> list[TimeFault]:
    """:func:`find_time_faults` with the limits of ``cfg`` for a stream ``kind`` (imu | gnss | encoder | points)."""
    max_gap, key = gap_limit(cfg, kind)
    return find_time_faults(t_ns, topic=topic, max_gap_s=max_gap, gap_key=key, log_ns=log_ns, inputs=cfg.inputs)


class StampMonitor:
    """:func:`find_time_faults` over a stream that arrives in pieces (the live path).

    ``check(t_ns, log_ns=None)`` returns the faults of the new piece, including the step
    from the last stamp of the previous piece; ``reset()`` forgets the previous piece.
    """

    def __init__(self, topic: str, cfg: Config, kind: str) -> None:
        self.topic = topic
        self.inputs = cfg.inputs
        self.max_gap_s, self.gap_key = gap_limit(cfg, kind)
        self.count = 0
        self._last_t: int | None = None
        self._last_log: int | None = None

    def reset(self) -> None:
        self._last_t = self._last_log = None

    def check(self, t_ns: np.ndarray | int, log_ns: np.ndarray | int | None = None) -> list[TimeFault]:
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        log = None if log_ns is None else np.atleast_1d(np.asarray(log_ns, dtype=np.int64))
        if t.size == 0:
            return []
        faults = find_time_faults(t, topic=self.topic, max_gap_s=self.max_gap_s, gap_key=self.gap_key,
                                  log_ns=log, inputs=self.inputs, first_index=self.count,
                                  t_prev_ns=self._last_t, log_prev_ns=self._last_log)
        self.count += int(t.size)
        self._last_t = int(t[-1])
        self._last_log = None if log is None else int(log[-1])
        return faults


def time_fault_error(faults: Sequence[TimeFault], t0_ns: int | None = None) -> DataError:
    """A DataError for the first fault of ``faults`` (how many more there are), with how to proceed."""
    first = faults[0]
    more = f" ({len(faults) - 1} more time faults follow)" if len(faults) > 1 else ""
    t_cut = "" if t0_ns is None else f" (at {(first.t_before_ns - int(t0_ns)) * 1e-9:.3f} s)"
    if first.kind == "gap":
        advice = (f"if the recording really has this gap, process the parts before and after it as separate bags "
                  f"(cut at stamp {format_stamp(first.t_before_ns)}{t_cut}), or raise {first.key} to bridge it")
    else:
        advice = (f"the stamps cannot be trusted across this point: process the parts before and after it as "
                  f"separate bags (cut at stamp {format_stamp(first.t_before_ns)}{t_cut}), or fix the stamps "
                  "(a sensor driver that takes its time from one clock)")
        if first.kind == "clock_jump":
            advice += ("; if the bag's log times are not receive times (a bag recorded from a faster playback), "
                       "set inputs.clock_jump_s: 0")
    return DataError(f"{first.describe(t0_ns)}{more}; {advice}")


def usable_imu(imu: ImuSamples, cfg: Config) -> np.ndarray:
    """(n,) bool: samples that pass the per-sample rules: finite, and below ``imu.gyro.saturation``
    / ``imu.accel.saturation`` on every axis (the rule ``prepare_imu`` and the live path share)."""
    finite = np.all(np.isfinite(imu.gyro), axis=1) & np.all(np.isfinite(imu.accel), axis=1)
    with np.errstate(invalid="ignore"):
        saturated = (np.max(np.abs(imu.gyro), axis=1) >= cfg.imu.gyro.saturation) | (
            np.max(np.abs(imu.accel), axis=1) >= cfg.imu.accel.saturation
        )
    out: np.ndarray = finite & ~saturated
    return out


def clean_imu_chunk(
    raws: Sequence[bytes | memoryview], cfg: Config, *, fmt: str = "cdr", topic: str = "", first_index: int = 0
) -> tuple[ImuSamples, list[SkippedMessage], np.ndarray]:
    """Serialized Imu messages by the rules of ``process``: (usable samples in message order, the
    malformed messages left out, the stamps (ns) of the samples :func:`usable_imu` dropped).

    For a consumer that streams (the live replay): ``load_sensor_data`` + ``prepare_imu`` apply the
    same rules to the whole topic (and sort, and drop repeated stamps)."""
    from msg_adapters.raw import imu_from_raw

    skipped: list[SkippedMessage] = []
    imu = imu_from_raw(raws, fmt=fmt, topic=topic, first_index=first_index, skipped=skipped)
    good = usable_imu(imu, cfg)
    return (imu if good.all() else imu.select(good)), skipped, imu.t_ns[~good]


def describe_dropped(topic: str, what: str, t_ns: np.ndarray, t0_ns: int, total: int, limit: int = 5) -> str:
    """``'/imu/data: 3 of 4800 <what> at 1.200, 1.205, 3.000 s from the start'``."""
    t = np.asarray(t_ns, dtype=np.int64)
    times = ", ".join(f"{(x - t0_ns) * 1e-9:.3f}" for x in t[:limit].tolist())
    tail = ", ..." if t.size > limit else ""
    return f"{topic}: {t.size} of {total} {what} at {times}{tail} s from the start"


def describe_skipped(topic: str, skipped: Sequence[SkippedMessage], t0_ns: int | None, total: int,
                     limit: int = 3) -> str:
    """A warning for malformed messages that were left out: count, first times and reasons."""
    parts = []
    for s in skipped[:limit]:
        at = "" if s.t_ns is None or t0_ns is None else f" at {(s.t_ns - t0_ns) * 1e-9:.3f} s"
        parts.append(f"message {s.index}{at}: {s.reason}")
    tail = "; ..." if len(skipped) > limit else ""
    return f"{topic}: {len(skipped)} of {total} messages unusable and left out ({'; '.join(parts)}{tail})"


def skipped_report(skipped: Sequence[SkippedMessage], t0_ns: int | None, limit: int = 20) -> list[dict[str, Any]]:
    """The first ``limit`` skipped messages as JSON rows (index, t_s, stamp, reason)."""
    rows = []
    for s in skipped[:limit]:
        rows.append({"index": s.index, "reason": s.reason,
                     "t_s": None if s.t_ns is None or t0_ns is None else (s.t_ns - t0_ns) * 1e-9,
                     "stamp": None if s.t_ns is None else format_stamp(s.t_ns)})
    return rows


MIN_BAD_REFUSED = 10  # fewer unusable messages than this are isolated, whatever their fraction of a short bag


def check_bad_fraction(topic: str, n_bad: int, total: int, cfg: Config, what: str = "messages") -> None:
    """DataError when more than ``inputs.max_bad_fraction`` of a topic's ``total`` (and at least
    :data:`MIN_BAD_REFUSED`) is unusable."""
    if total and n_bad >= MIN_BAD_REFUSED and n_bad > cfg.inputs.max_bad_fraction * total:
        raise DataError(
            f"topic {topic}: {n_bad} of {total} {what} ({100.0 * n_bad / total:.1f} %) are unusable, more than "
            f"inputs.max_bad_fraction = {cfg.inputs.max_bad_fraction:g}: the sensor or its driver is faulty over "
            "long stretches; check the recording (kls-fusion info) or raise inputs.max_bad_fraction"
        )
