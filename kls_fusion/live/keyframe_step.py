"""One step of the smoother at a keyframe, its start from an accepted alignment, and a change of
the IMU delay: the smoother session, the GNSS gate, the vehicle constraint and the IMU-rate
output brought together (docs/live_engine.md, "Model", "Timing").

A keyframe at physical time ``t_new``: the IMU prediction from the newest keyframe, the
vehicle constraint's factor (``live.nhc.enabled``), the zero-velocity factor at standstill
(``standstill.enabled``), the GNSS epoch through the innovation
gate, the smoother update, then a pending IMU delay estimate applied or a due restart, and
the output propagation rebuilt from the new keyframe.  ``log`` keeps one record per update.
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from kls_fusion.live.alignment_window import InitialState
from kls_fusion.live.counters import EngineCounters, KeyframeRecord
from kls_fusion.live.gnss import FORCED, REJECTED, GnssEpoch, GnssGate
from kls_fusion.live.imu_buffer import NS, ImuBuffer
from kls_fusion.live.imu_timing import DelayTracker, TimingEstimate
from kls_fusion.live.propagation import OutputPropagator
from kls_fusion.live.smoother import SmootherSession
from kls_fusion.live.standstill import StandstillFactor
from kls_fusion.live.vehicle_constraint import VehicleConstraint


class KeyframeStep:
    """``last_gnss_ns``: physical time of the last keyframe with an accepted GNSS epoch (None
    after a reset); ``log``: the newest 200 000 :class:`KeyframeRecord` (kept across resets)."""

    def __init__(self, session: SmootherSession, output: OutputPropagator, buffer: ImuBuffer, delay: DelayTracker,
                 gate: GnssGate, vehicle: VehicleConstraint | None, counters: EngineCounters,
                 standstill: StandstillFactor | None = None) -> None:
        self.session, self.output, self.buffer, self.delay = session, output, buffer, delay
        self.gate, self.vehicle, self.counters, self.standstill = gate, vehicle, counters, standstill
        self.log: deque[KeyframeRecord] = deque(maxlen=200_000)
        self.last_gnss_ns: int | None = None

    def clear(self) -> None:
        """Forget the gate's state and the last GNSS time (an engine reset); the log is kept."""
        self.gate.clear()
        self.last_gnss_ns = None

    def rebuild_output(self, state: str) -> None:
        """Restart the IMU-rate output from the newest keyframe."""
        s = self.session
        assert s.kf is not None
        self.output.rebuild(s.kf, s.params(s.kf.pose.translation()), s.s_hat, state)

    def start(self, init: InitialState, state: str) -> None:
        """Start the smoother at the alignment's first epoch from the fit's joint covariance."""
        s = self.session
        cov = np.zeros((s.dim, s.dim))
        cov[0:16, 0:16] = init.cov
        if s.est_lever:
            cov[16:19, 16:19] = s.l_var
        s.start(init.t_ns, init.pose, init.v_map, init.bias, init.scale, cov)
        self.rebuild_output(state)
        self.last_gnss_ns = init.t_ns

    def add(self, t_new: int, epoch: GnssEpoch | None, state: str) -> None:
        """Add the keyframe at physical t_new (with the GNSS epoch if given) and update."""
        from gtsam.symbol_shorthand import V, X

        wall0, cpu0 = time.perf_counter(), time.thread_time()
        s, c = self.session, self.counters
        pred = s.predict(t_new)
        factors = []
        if self.vehicle is not None:
            k1 = pred.kf.index + 1
            f = self.vehicle.factor(X(k1), V(k1), t_new, pred.nav, pred.kf.bias, self.output.inv_scale, s.w_ie)
            if f is not None:
                factors.append(f)
                c.nhc_factors += 1
        if self.standstill is not None:
            k1 = pred.kf.index + 1
            f = self.standstill.factor(X(k1), V(k1), t_new, pred.nav, pred.kf.bias, self.output.inv_scale, s.w_ie)
            if f is not None:
                factors.append(f)
                c.zupt_factors += 1
        nis, used = float("nan"), None
        if epoch is not None:
            enu = epoch[2]
            verdict, nis, cov_g = self.gate.check(t_new, pred, s.l_imu_gnss, enu, epoch[3])
            c.gnss_rejected += verdict == REJECTED
            c.gnss_forced += verdict == FORCED
            if verdict != REJECTED:
                c.gnss_used += 1
                self.last_gnss_ns = t_new
                used = (enu, cov_g)
        ok = s.update(pred, factors, used)
        c.keyframes += 1
        est = self.delay.take_pending() if ok else None
        if est is not None:
            if self.delay.differs(est, self.buffer.delay_ns / NS):
                self.apply_timing(est, state)
            else:
                self.delay.timing = est
        elif ok and s.restart_due():
            s.restart()
            self.rebuild_output(state)
        self.rebuild_output(state)
        self.log.append(KeyframeRecord(t_new, time.perf_counter() - wall0, used is not None, nis,
                                       time.thread_time() - cpu0))

    def new_timing(self, est: TimingEstimate, state: str) -> bool:
        """A new IMU delay estimate from the head's reversals: with the smoother running, applied
        after the next keyframe; before it, at once (True when it changed the delay: the alignment
        window is to restart)."""
        if self.session.kf is not None:
            self.delay.pending = est
            return False
        changed = self.delay.differs(est, self.buffer.delay_ns / NS)
        if changed:
            self.apply_timing(est, state)
        self.delay.timing = est
        return changed

    def apply_timing(self, est: TimingEstimate, state: str) -> None:
        """Switch to a new IMU delay; restart with the attitude advanced by omega * (new - old delay)."""
        old_delay = self.buffer.delay_ns
        self.buffer.delay_ns = int(round(est.delay_s * NS))
        self.delay.timing = est
        self.counters.timing_updates += 1
        kf = self.session.kf
        if kf is None or self.session.smoother is None:
            return
        omega = np.asarray(self.output.gyr, dtype=float) - kf.bias.gyroscope()
        self.session.retime((self.buffer.delay_ns - old_delay) / NS, omega, est.delay_sigma_s)
        self.rebuild_output(state)
