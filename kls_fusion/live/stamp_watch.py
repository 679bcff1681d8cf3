"""The IMU clock as the live engine sees it: the newest stamp, jumps back, gaps.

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
from typing import Any

import numpy as np

NS = 1_000_000_000
BACK_RUN_NS = NS // 10  # a run of increasing stamps this long after a step back is a jump


class StampWatch:
    """``newest``: the newest raw IMU stamp (ns, None after a reset); ``first``: the first
    since the (re)start; ``reorder_ns`` / ``max_jump_ns`` the limits (live.reorder_buffer_s,
    live.max_time_jump_s)."""

    def __init__(self, reorder_ns: int, max_jump_ns: int) -> None:
        self.reorder_ns = reorder_ns
        self.max_jump_ns = max_jump_ns
        self.newest: int | None = None
        self.first: int | None = None
        self.hold_since: int | None = None
        self._run: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._run_counts = (0, 0, 0)

    def clear(self) -> None:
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

    def backward(self, t_ns: int, g: np.ndarray, a: np.ndarray, counters: Any) -> list[tuple[int, np.ndarray, np.ndarray]] | None:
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

    @staticmethod
    def gap_turn(newest: int, t_ns: int, g: np.ndarray, g_prev: np.ndarray | None) -> tuple[float, str]:
        """(degrees the body turns across the gap from ``newest`` to t_ns at the mean rate of
        the samples around it, the sentence saying that a turn of more than 45 deg resets)."""
        gap_s = (t_ns - newest) / NS
        g0 = g if g_prev is None else g_prev
        turn = math.degrees(float(np.linalg.norm(0.5 * (g + g0))) * gap_s)
        return turn, (f"IMU gap of {gap_s:.3f} s at stamp {newest / NS:.3f} s with {turn:.0f} deg of rotation "
                      "across it (more than 45 deg cannot be bridged): engine reset, aligning again")
