"""Input out of line, as the live engine sees it: late and out-of-order IMU samples, IMU gaps,
GNSS stamps off the IMU clock, and the IMU kept before tracking (docs/live_engine.md,
"Out-of-order input", "Time jumps", "Bounded memory over hours").

Each check counts its events in :class:`~kls_fusion.live.counters.EngineCounters` and returns
its verdict; the engine performs the resets.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.gnss import GnssQueue
from kls_fusion.live.imu_buffer import NS, ImuBuffer
from kls_fusion.live.stamp_watch import StampWatch
from kls_fusion.live.states import ALIGNING, PUBLISHING


class InputChecks:
    """The checks over the engine's IMU buffer, input clocks, GNSS queue and alignment window."""

    def __init__(self, buffer: ImuBuffer, watch: StampWatch, gnss: GnssQueue, window: AlignmentWindow,
                 counters: EngineCounters) -> None:
        self.buffer, self.watch, self.gnss, self.window, self.counters = buffer, watch, gnss, window, counters

    def late_imu(self, t_ns: int, g: np.ndarray, a: np.ndarray, kf_ns: int | None, state: str) -> bool:
        """A sample not newer than the newest: inserted when newer than the last keyframe
        ``kf_ns`` (or the alignment window's end), else dropped; counted either way.  True when
        it was inserted out of order (the output propagation is to be redone)."""
        c = self.counters
        if t_ns == self.watch.newest:
            c.imu_duplicate += 1
            return False
        floor = kf_ns if kf_ns is not None else (
            self.window.t if state == ALIGNING and self.window.active else -(2**62))
        if t_ns - self.buffer.delay_ns <= floor or t_ns <= self.buffer.floor:
            c.imu_late += 1
        elif not self.buffer.insert(t_ns, g, a):
            c.imu_duplicate += 1
        else:
            c.imu_out_of_order += 1
            return True
        return False

    def imu_gap(self, newest: int, t_ns: int, g: np.ndarray, state: str) -> bool:
        """An IMU gap longer than the reorder buffer (shorter than live.max_time_jump_s):
        tracking, bridged with the output held until GNSS agrees, or a reset (True) when the
        body turns too far across it; aligning, the window restarts after it."""
        if state in PUBLISHING:
            if self.watch.unbridgeable_gap(newest, t_ns, g, self.buffer.last_gyro(), state):
                return True
            self.watch.hold_since = t_ns - self.buffer.delay_ns
        elif state == ALIGNING and self.window.active:
            self.window.clear()
        return False

    def gnss_clock(self, t_ns: np.ndarray, state: str) -> tuple[np.ndarray, float | None]:
        """(mask of GNSS stamps within live.reorder_buffer_s of the newest IMU stamp (physical
        time), the clock offset (s) when the clocks disagree while tracking, else None).  The
        others are dropped (ahead: gnss_clock_mismatch; behind: gnss_late); three in a row make
        a warning, and a reset when tracking."""
        w = self.watch
        assert w.newest is not None
        chk = self.gnss.check_clock(t_ns, w.newest - self.buffer.delay_ns, stop_on_alarm=state in PUBLISHING)
        self.counters.gnss_clock_mismatch += chk.ahead
        self.counters.gnss_late += chk.behind
        if w.hold_since is not None and chk.newest_good_ns is not None and chk.newest_good_ns >= w.hold_since:
            w.hold_since = None
        for offset in chk.alarms_ns:
            w.clock_alarm(offset, state, chk.stopped)
        return chk.ok, (chk.alarms_ns[-1] / NS if chk.stopped else None)

    def bound_before_tracking(self, newest_raw: int, max_s: float) -> None:
        """Without GNSS (waiting) or with an alignment window that stopped growing, keep only
        the last ``max_s`` (live.alignment.max_s) + 1 s of IMU: memory stays bounded whatever the input."""
        cut = newest_raw - int((max_s + 1.0) * NS)
        win = self.window
        if win.active and win.epochs and win.epochs[0][0] + self.buffer.delay_ns < cut:
            win.clear()  # the window would lose its start: begin a new one
        self.buffer.prune_before(cut)
