"""The input clocks as the live engine sees them: the newest IMU stamp, jumps, gaps, and the
record of each (a sentence in ``events``, an entry in ``time_jumps``).

Model (docs/live_engine.md, "Time jumps", like robot_localization's reset_on_time_jump): a
sample older than the newest by more than the reorder buffer starts a run; stamps that keep
increasing from there for 0.1 s are a clock that jumped back (the engine resets and takes
the run as its new start), anything else is a late sample.  A step forward by more than
``live.max_time_jump_s`` is a jump; a gap longer than the reorder buffer is bridged unless
the body turns by more than 45 deg across it.  ``hold_since``: the physical time of a
bridged gap's end, output held until a GNSS fix after it agrees with the IMU's stamps.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from kls_fusion.live.counters import EngineCounters

NS = 1_000_000_000
BACK_RUN_NS = NS // 10  # a run of increasing stamps this long after a step back is a jump
MAX_GAP_TURN_DEG = 45.0  # the most rotation across an IMU gap that interpolation can bridge

Sample = tuple[int, np.ndarray, np.ndarray]


class StampWatch:
    """``newest``: the newest raw IMU stamp (ns, None after a reset); ``first``: the first
    since the (re)start; the limits live.reorder_buffer_s and live.max_time_jump_s (s)."""

    def __init__(self, reorder_s: float, max_jump_s: float) -> None:
        self.reorder_s = reorder_s
        self.max_jump_s = max_jump_s
        self.reorder_ns = int(reorder_s * NS)
        self.max_jump_ns = int(max_jump_s * NS)
        self.newest: int | None = None
        self.first: int | None = None
        self.hold_since: int | None = None
        self._run: list[Sample] = []
        self._run_counts = (0, 0, 0)
        self.events: deque[str] = deque(maxlen=200)  # warnings in words (time jumps, clock mismatch)
        self.time_jumps: list[dict[str, Any]] = []

    def clear(self) -> None:
        """Forget the stamps (an engine reset); the events and jumps are kept."""
        self.newest = None
        self.first = None
        self.hold_since = None
        self._run.clear()

    def elapsed_s(self) -> float:
        """Seconds of IMU since the (re)start (0 before a sample)."""
        if self.newest is None or self.first is None:
            return 0.0
        return (self.newest - self.first) / NS

    def is_behind(self, t_ns: int) -> bool:
        """A sample not newer than the newest is behind the reorder window, or continues a run."""
        assert self.newest is not None
        return t_ns < self.newest - self.reorder_ns or bool(self._run and t_ns > self._run[-1][0])

    def forward(self) -> None:
        """An in-order sample: any run back ends."""
        self._run.clear()

    def backward(self, t_ns: int, g: np.ndarray, a: np.ndarray, counters: EngineCounters) -> list[Sample] | None:
        """A sample behind the reorder window: the run's samples once they make a jump (the
        run's late / out-of-order / duplicate counts undone, its samples uncounted, to be fed
        again), else None (a late sample)."""
        run = self._run
        if run and t_ns <= run[-1][0]:
            run.clear()
        c = counters
        if not run:  # what the run's samples will have been counted as, undone at a jump
            self._run_counts = (c.imu_late, c.imu_out_of_order, c.imu_duplicate)
        run.append((t_ns, g.copy(), a.copy()))
        if run[-1][0] - run[0][0] < BACK_RUN_NS:
            return None
        samples = list(run)
        c.imu_late, c.imu_out_of_order, c.imu_duplicate = self._run_counts  # kept after all
        c.imu -= len(samples)
        return samples

    def warn(self, text: str) -> None:
        t = self.newest
        self.events.append(text if t is None else f"at IMU stamp {t / NS:.3f} s: {text}")

    def record(self, topic: str, old_ns: int, new_ns: int, state: str, **extra: Any) -> None:
        """An entry of ``time_jumps``: the stamps of ``topic`` went from old_ns to new_ns."""
        self.time_jumps.append({"topic": topic, "from_s": old_ns / NS, "to_s": new_ns / NS,
                                "jump_s": (new_ns - old_ns) / NS, "state": state, **extra})

    def jump(self, topic: str, old_ns: int, new_ns: int, state: str, tracked: bool) -> None:
        """Stamps of ``topic`` jumped from old_ns to new_ns beyond the limits: say so."""
        dt = (new_ns - old_ns) / NS
        limit = (f"the reorder buffer live.reorder_buffer_s {self.reorder_s:g} s" if dt < 0
                 else f"live.max_time_jump_s {self.max_jump_s:g} s")
        self.events.append(f"{topic} stamps jumped {'back' if dt < 0 else 'forward'} {abs(dt):.3f} s at stamp "
                           f"{old_ns / NS:.3f} s (beyond {limit}): engine reset" + (", aligning again" if tracked else ""))
        self.record(topic, old_ns, new_ns, state)

    def unbridgeable_gap(self, newest: int, t_ns: int, g: np.ndarray, g_prev: np.ndarray | None, state: str) -> bool:
        """Whether the gap from ``newest`` to t_ns turns the body (at the mean rate of the
        samples around it, rad/s) by more than 45 deg: then said and recorded."""
        gap_s = (t_ns - newest) / NS
        g0 = g if g_prev is None else g_prev
        turn = math.degrees(float(np.linalg.norm(0.5 * (g + g0))) * gap_s)
        if not turn > MAX_GAP_TURN_DEG:
            return False
        self.events.append(f"IMU gap of {gap_s:.3f} s at stamp {newest / NS:.3f} s with {turn:.0f} deg of rotation "
                           "across it (more than 45 deg cannot be bridged): engine reset, aligning again")
        self.record("IMU", newest, t_ns, state, gap=True)
        return True

    def clock_alarm(self, offset_ns: int, state: str, reset: bool) -> None:
        """Three GNSS fixes in a row ``offset_ns`` off the newest IMU stamp: say so (and record
        the reset)."""
        self.warn(f"GNSS stamps {abs(offset_ns) / NS:.3f} s {'ahead of' if offset_ns > 0 else 'behind'} the newest "
                  f"IMU stamp for 3 fixes (limit live.reorder_buffer_s {self.reorder_s:g} s): the clocks disagree "
                  "or a sensor stalled; such fixes are dropped" + ("; engine reset" if reset else ""))
        if reset:
            assert self.newest is not None
            self.time_jumps.append({"topic": "GNSS", "from_s": self.newest / NS, "to_s": self.newest / NS,
                                    "jump_s": offset_ns / NS, "state": state})
