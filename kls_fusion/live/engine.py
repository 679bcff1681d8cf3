"""The live engine: a GTSAM fixed-lag smoother over IMU keyframes with GNSS lever-arm factors.

Fed with plain containers (no ROS): ``add_imu`` per sample (returns the propagated pose of
``imu`` in ``map`` at that sample), ``add_gnss`` (NavSatFix batches), ``add_frame_angles``
(encoder).  Everything inside is int64 nanoseconds of *physical* time (IMU stamp minus
the IMU delay); the maths uses float64 seconds relative to the first IMU stamp.  The model,
the initialisation, time jumps, timing, bounded memory and the vehicle constraint are
described in docs/live_engine.md.

:class:`LiveEngine` coordinates the parts, each in its own module: the raw IMU samples
(:class:`~kls_fusion.live.imu_buffer.ImuBuffer`), the head angle track
(:class:`~kls_fusion.live.head_angle.HeadAngleTrack`), the GNSS reorder buffer and gate
(:mod:`kls_fusion.live.gnss`), the initial alignment
(:class:`~kls_fusion.live.alignment_window.AlignmentWindow`), the smoother session
(:class:`~kls_fusion.live.smoother.SmootherSession`), the IMU-rate output
(:class:`~kls_fusion.live.propagation.OutputPropagator`), the vehicle motion constraint
(:class:`~kls_fusion.live.vehicle_constraint.VehicleConstraint`), the IMU delay
(:class:`~kls_fusion.live.imu_timing.DelayTracker`) and the input clocks
(:class:`~kls_fusion.live.stamp_watch.StampWatch`).  It owns the state machine (waiting,
aligning, tracking, dead reckoning), the event loop that turns buffered input into
keyframes, the resets, and the reports (:meth:`LiveEngine.health`,
:meth:`LiveEngine.not_aligned_reason`).
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.geometry.earth import earth_rate_enu
from kls_fusion.geometry.head import head_model
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.live.alignment import AlignmentResult
from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.counters import EngineCounters, KeyframeRecord
from kls_fusion.live.gnss import (
    FIXED,
    FLOAT,
    FORCED,
    REJECTED,
    GnssEpoch,
    GnssGate,
    GnssQueue,
    classify_fixes,
)
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import NS, ImuBuffer, ImuNoise
from kls_fusion.live.imu_timing import DelayTracker, TimingEstimate
from kls_fusion.live.propagation import LivePose, OutputPropagator
from kls_fusion.live.smoother import SmootherSession
from kls_fusion.live.stamp_watch import StampWatch
from kls_fusion.live.standstill import StandstillFactor
from kls_fusion.live.vehicle_constraint import VehicleConstraint
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples

__all__ = ["LiveEngine", "LivePose", "EngineCounters", "KeyframeRecord", "STATE_CODES", "WAITING", "ALIGNING",
           "TRACKING", "DEAD_RECKONING"]

WAITING = "waiting"  # no usable GNSS yet
ALIGNING = "aligning"
TRACKING = "tracking"
DEAD_RECKONING = "dead_reckoning"  # tracking without accepted GNSS for > live.gnss.outage_s (>= 2.5 GNSS periods)
STATE_CODES = {WAITING: 0, ALIGNING: 1, TRACKING: 2, DEAD_RECKONING: 3}


def _gtsam() -> Any:
    import gtsam

    return gtsam


class LiveEngine:
    """Sliding-window GNSS/IMU smoother with IMU-rate output; see the module docstring.

    ``cfg``: the project configuration (sections ``imu``, ``gnss``, ``extrinsics``, ``frame``,
    ``live``).  ``origin_lla`` overrides ``frame.origin_lla``; without either the first
    fixed GNSS epoch becomes the map origin.  ``auto_update``: ``add_imu`` also runs
    :meth:`update` (the smoother); with False the caller runs it (e.g. to time the two
    parts separately, or to run the smoother at its own pace).
    """

    def __init__(self, cfg: Config, *, origin_lla: np.ndarray | list[float] | None = None,
                 auto_update: bool = True) -> None:
        gtsam = _gtsam()
        self.cfg, self.auto_update = cfg, auto_update
        live, imu = cfg.live, cfg.imu
        for key in ("keyframe_rate_hz", "lag_s", "max_time_jump_s"):
            if getattr(live, key) <= 0:
                raise ConfigError(f"config key 'live.{key}' must be positive, got {getattr(live, key)}")
        self._kf_period_ns = int(NS / live.keyframe_rate_hz)
        # timing model: physical = stamp - delay; gyro corrected = gyro / (1 + prior scale)
        given = list(imu.gyro.scale_prior_ppm or [])
        prior_ppm = np.asarray(given, dtype=float) if len(given) == 3 else np.zeros(3)
        self._buffer = ImuBuffer(int(round(imu.delay_s * NS)), 1.0 / (1.0 + prior_ppm * 1e-6))
        self.counters = EngineCounters()
        noise = ImuNoise.from_config(cfg)
        self._session = s = SmootherSession(gtsam, cfg, self._buffer, noise, self.counters)
        prior = np.concatenate([s.bias_prior_sigma, [s.scale_sigma]])
        self._window = AlignmentWindow(gtsam, cfg, self._buffer, noise, prior, self.counters)
        self._output = OutputPropagator(gtsam, self._buffer)
        head = head_model(cfg.extrinsics)
        self._head = HeadAngleTrack(head.encoder_offset, head.l_base_imu, sense=head.encoder_sense,
                                    R_head_imu=head.R_head_imu)
        self._gnss = GnssQueue(int(live.reorder_buffer_s * NS))
        self._gate = GnssGate(live.gnss.gate_chi2, live.gnss.reset_s)
        self._vehicle = VehicleConstraint(cfg, self._head, self._buffer) if live.nhc.enabled else None
        self._standstill = StandstillFactor(cfg, self._head, self._buffer) if cfg.standstill.enabled else None
        self._watch = StampWatch(live.reorder_buffer_s, live.max_time_jump_s)
        origin = origin_lla if origin_lla is not None else (cfg.frame.origin_lla or None)
        self.frame: LocalFrame | None = None
        if origin is not None:
            self._set_frame(LocalFrame(origin))
        self._delay = DelayTracker(live.estimate_imu_timing, 3.0 * s.scale_sigma)
        self.state = WAITING
        self.keyframe_log: deque[KeyframeRecord] = deque(maxlen=200_000)
        self._last_gnss_ns: int | None = None

    def _set_frame(self, frame: LocalFrame) -> None:
        self.frame = frame
        self._session.set_frame(frame, earth_rate_enu(frame.lat0_rad))

    # ------------------------------------------------------------------ public API

    @property
    def origin_lla(self) -> np.ndarray | None:
        return None if self.frame is None else self.frame.origin_lla.copy()

    @property
    def delay_s(self) -> float:
        return self._buffer.delay_ns / NS

    @property
    def timing(self) -> TimingEstimate | None:
        """The IMU delay estimate in use (None before the first reversal)."""
        return self._delay.timing

    @property
    def l_imu_gnss(self) -> np.ndarray:
        """The GNSS lever arm (3,) m imu axes: the smoother's estimate, or the configured one."""
        return self._session.l_imu_gnss

    @property
    def alignment(self) -> AlignmentResult | None:
        return self._window.result

    @property
    def align_status(self) -> str:
        return self._window.status

    @property
    def last_pose(self) -> LivePose | None:
        """The newest pose of the output propagation (None before tracking)."""
        return self._output.last_pose

    @property
    def events(self) -> deque[str]:
        """Warnings in words (time jumps, clock mismatch), the newest 200; the caller may pop them."""
        return self._watch.events

    @property
    def time_jumps(self) -> list[dict[str, Any]]:
        """One entry per reset for a time jump: topic, from_s, to_s, jump_s, state."""
        return self._watch.time_jumps

    @property
    def tracking(self) -> bool:
        """Tracking or dead reckoning: poses are published."""
        return self.state in (TRACKING, DEAD_RECKONING)

    @property
    def gnss_clock_disagrees(self) -> bool:
        """The last three or more GNSS fixes were dropped for stamps off the IMU's."""
        return self._gnss.mismatch_run >= 3

    def add_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> LivePose | None:
        """One IMU sample (raw stamp int ns, rad/s, m/s^2 in imu axes) -> the pose at it, or None.

        None while waiting/aligning, and for samples that arrive late or out of order
        (those are inserted into the window when still possible; the next pose includes them).
        """
        t_ns, g, a = int(t_ns), np.asarray(gyro, dtype=float), np.asarray(accel, dtype=float)
        self.counters.imu += 1
        self._delay.add_imu(t_ns, float(g[2]))
        w = self._watch
        if w.newest is not None and t_ns <= w.newest:
            run = w.backward(t_ns, g, a, self.counters) if w.is_behind(t_ns) else None
            if run is None:
                self._late_imu(t_ns, g, a)
            else:  # a clock that jumped back: reset, the run is the new start
                self._reset_for_jump("IMU", w.newest, run[0][0])
                for t, gg, aa in run:
                    self.add_imu(t, gg, aa)
            return None
        w.forward()
        if w.newest is not None and t_ns - w.newest > w.max_jump_ns:
            self._reset_for_jump("IMU", w.newest, t_ns)
        if w.newest is not None and t_ns - w.newest > NS // 2:
            self.counters.imu_gaps += 1
        if w.newest is not None and t_ns - w.newest > w.reorder_ns:
            self._imu_gap(w.newest, t_ns, g)
        if w.newest is None:  # the first sample since the (re)start
            self._session.epoch_ns = w.first = t_ns
        self._buffer.append(t_ns, g, a)
        w.newest = t_ns
        if self._session.kf is None and len(self._buffer) % 1024 == 0:
            self._bound_buffer_before_tracking(t_ns)
        if self.auto_update:
            self._advance()
        if not self.tracking:
            return None
        t_phys = t_ns - self._buffer.delay_ns
        if t_phys <= self._output.t:
            return self._output.last_pose
        pose = self._output.step(t_phys, g, a, self.state)
        return None if w.hold_since is not None else pose

    def update(self) -> int:
        """Release buffered GNSS epochs, align or add keyframes up to the watermark and run
        the smoother; returns the number of keyframes added."""
        before = self.counters.keyframes
        self._advance()
        return self.counters.keyframes - before

    def add_imu_batch(self, imu: ImuSamples) -> PoseSamples:
        """Feed many samples; the poses produced (one per accepted in-order sample)."""
        t_out: list[int] = []
        p_out: list[np.ndarray] = []
        q_out: list[np.ndarray] = []
        for t, g, a in zip(imu.t_ns.tolist(), imu.gyro, imu.accel):
            pose = self.add_imu(t, g, a)
            if pose is not None and (not t_out or pose.t_ns > t_out[-1]):
                t_out.append(pose.t_ns)
                p_out.append(pose.p)
                q_out.append(pose.q)
        n = len(t_out)
        return PoseSamples(t_ns=np.asarray(t_out, dtype=np.int64), p=np.asarray(p_out, dtype=float).reshape(n, 3),
                           q=np.asarray(q_out, dtype=float).reshape(n, 4))

    def add_gnss(self, fixes: GnssFixes) -> None:
        """GNSS fixes (one or more); they wait in the reorder buffer until the IMU passes them."""
        n, c = len(fixes), self.counters
        if n == 0:
            return
        c.gnss += n
        quality, cov = classify_fixes(fixes, self.cfg.gnss)
        usable = (quality == FIXED) | (quality == FLOAT)
        c.gnss_low_quality += int(n - usable.sum())
        if not usable.any():
            return
        if self.frame is None:
            if not (quality == FIXED).any():  # no fixed epoch to place the map origin
                c.gnss_low_quality += int(usable.sum())
                return
            self._set_frame(LocalFrame(fixes.lla[int(np.flatnonzero(quality == FIXED)[0])]))
        if self._watch.newest is not None:
            usable = usable & self._clock_check(fixes.t_ns)
            if not usable.any():
                return
        assert self.frame is not None
        kf = self._session.kf
        self._gnss.add(fixes.t_ns[usable].tolist(), self.frame.lla_to_enu(fixes.lla[usable]), cov[usable],
                       quality[usable].tolist(), None if kf is None else kf.t_ns, c)
        if self.state == WAITING:
            self.state = ALIGNING

    def add_frame_angles(self, angles: FrameAngles) -> None:
        """Encoder angles of the head (rad, may wrap at +-pi); stamps are physical time."""
        for t, ang in zip(angles.t_ns.tolist(), angles.angle.tolist()):
            self.counters.encoder += 1
            self._delay.add_encoder(t, ang)
            self._head.add(t, ang)
        est = self._delay.poll()
        if est is not None and self._session.kf is not None:
            self._delay.pending = est  # applied after the next keyframe
        elif est is not None:
            if self._delay.differs(est, self.delay_s):
                self._apply_timing(est)
                self._window.clear()  # restart the alignment window with the new timing
            self._delay.timing = est

    def frame_angle_at(self, t_ns: int) -> float | None:
        """Unwrapped encoder angle (rad) at physical time t (linear, extrapolated <= 0.1 s)."""
        return self._head.angle_at(t_ns)

    def base_pose(self, pose: LivePose) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_map_base (3,), R_map_base (3, 3)) from the imu pose and the encoder angle, or None.

        R_base_imu = Rz(angle + extrinsics.encoder_offset_deg), p_map_base = p_map_imu -
        R_map_imu l_base_imu (extrinsics.l_base_imu: the imu origin from the base origin on
        the head's axis, in imu axes -- the vector that is fixed on the rotating head; the
        simulator's convention, truth/calibration.yaml).
        """
        return self._head.base_pose(pose.t_ns, pose.p, pose.R_map_imu)

    def reset(self) -> None:
        """Forget the inputs and the smoother (a time jump): waiting for GNSS and aligning
        again.  Kept: the map frame, the IMU delay, the lever arm estimate, counters and events."""
        self.state = WAITING
        for part in (self._buffer, self._watch, self._gnss, self._gate, self._head, self._session, self._output,
                     self._delay):
            part.clear()
        self._last_gnss_ns = None
        self._window.reset("reset after a time jump; no GNSS fix since")

    # ------------------------------------------------------------------ reports

    def not_aligned_reason(self) -> str | None:
        """Why the engine is not tracking, in words with numbers (None while tracking)."""
        if self.tracking:
            return None
        c, jumps = self.counters, self.time_jumps
        since = f" since the reset at stamp {jumps[-1]['to_s']:.3f} s" if jumps else ""
        head = f"not aligned after {self._watch.elapsed_s():.1f} s of IMU{since}: "
        period = self.gnss_period_s()
        rate = f" at {1.0 / period:.1f} Hz GNSS" if math.isfinite(period) and period > 0 else ""
        if self._watch.newest is None:
            return head + "no IMU sample" + (f" ({c.gnss} GNSS fixes received)" if c.gnss else "")
        if c.gnss == 0:
            return head + "no GNSS fix received"
        if self._gnss.mismatch_run > 0:
            off = self._gnss.mismatch_s
            return head + (f"the GNSS stamps are {abs(off):.3f} s {'ahead of' if off > 0 else 'behind'} the IMU's "
                           f"(limit live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} s); "
                           f"{c.gnss_clock_mismatch + c.gnss_late} fixes dropped")
        if self.frame is None:
            return head + (f"none of {c.gnss} GNSS fixes is fixed (status >= gnss.fixed.min_status and sigma "
                           "<= gnss.fixed.max_sigma_h) to place the map origin; set frame.origin_lla")
        if c.gnss_low_quality >= c.gnss and self.state == WAITING:
            return head + f"none of {c.gnss} GNSS fixes is usable (single or no fix)"
        return head + self._window.reason(rate)

    def gnss_period_s(self) -> float:
        """Median interval of the recent usable GNSS epochs (s; nan before two)."""
        return self._gnss.period_s()

    def outage_ns(self) -> int:
        """Time without accepted GNSS after which the state is dead reckoning: live.gnss.outage_s,
        and at least 2.5 GNSS periods (a 1 Hz receiver is not in an outage between epochs)."""
        period = self.gnss_period_s()
        return int(max(self.cfg.live.gnss.outage_s, 2.5 * period if math.isfinite(period) else 0.0) * NS)

    def smoother_size(self) -> tuple[int, int]:
        """(factor slots, values) held by the smoother now (0, 0) before it starts."""
        return self._session.size()

    def health(self) -> dict[str, Any]:
        """A flat summary for /diagnostics and replay reports."""
        slots, values = self.smoother_size()
        h: dict[str, Any] = {"state": self.state, "factor_slots": slots, "values": values, **self.counters.__dict__}
        last, newest = self._output.last_pose, self._watch.newest
        if last is not None and newest is not None:
            cov = last.cov
            h["sigma_position_m"] = float(math.sqrt(max(cov[0, 0] + cov[1, 1] + cov[2, 2], 0.0)))
            h["sigma_heading_deg"] = math.degrees(math.sqrt(max(cov[5, 5], 0.0)))
            age_ns = newest - self._buffer.delay_ns - (self._last_gnss_ns or 0)
            h["gnss_age_s"] = age_ns / NS if self._last_gnss_ns else float("inf")
        h["imu_delay_s"] = self.delay_s
        h["zupt_factors"] = self._standstill.n_factors if self._standstill is not None else 0
        h.update(self._session.calibration_health(float(self._buffer.inv_scale[2])))
        h["timing_reversals"] = self.timing.n_reversals if self.timing else 0
        h["alignment"] = self.not_aligned_reason() or self.align_status
        h["aligning_s"] = 0.0 if self.tracking else self._watch.elapsed_s()
        h["gnss_period_s"] = self.gnss_period_s()
        recent = list(self.keyframe_log)[-200:]
        if recent:
            h["update_ms_p99"] = float(np.percentile([r.duration_s for r in recent], 99) * 1e3)
        return h

    def drain_keyframe_log(self) -> list[KeyframeRecord]:
        out = list(self.keyframe_log)
        self.keyframe_log.clear()
        return out

    # ------------------------------------------------------------------ input out of line

    def _late_imu(self, t_ns: int, g: np.ndarray, a: np.ndarray) -> None:
        """A sample not newer than the newest: inserted when newer than the last keyframe (or
        the alignment window's end), else dropped; counted either way."""
        c, kf = self.counters, self._session.kf
        if t_ns == self._watch.newest:
            c.imu_duplicate += 1
            return
        floor = kf.t_ns if kf is not None else (
            self._window.t if self.state == ALIGNING and self._window.active else -(2**62))
        if t_ns - self._buffer.delay_ns <= floor or t_ns <= self._buffer.floor:
            c.imu_late += 1
        elif not self._buffer.insert(t_ns, g, a):
            c.imu_duplicate += 1
        else:
            c.imu_out_of_order += 1
            if self.tracking:
                self._rebuild_output()

    def _imu_gap(self, newest: int, t_ns: int, g: np.ndarray) -> None:
        """An IMU gap longer than the reorder buffer (shorter than live.max_time_jump_s):
        tracking, bridged with the output held until GNSS agrees, or a reset when the body
        turns too far across it; aligning, the window restarts after it."""
        if self.tracking:
            if self._watch.unbridgeable_gap(newest, t_ns, g, self._buffer.last_gyro(), self.state):
                self._count_reset()
            else:
                self._watch.hold_since = t_ns - self._buffer.delay_ns
        elif self.state == ALIGNING and self._window.active:
            self._window.clear()

    def _clock_check(self, t_ns: np.ndarray) -> np.ndarray:
        """Mask of GNSS stamps within live.reorder_buffer_s of the newest IMU stamp (physical
        time); the others are dropped (ahead: gnss_clock_mismatch; behind: gnss_late).  Three
        in a row make a warning, and a reset when tracking: the clocks disagree."""
        w = self._watch
        assert w.newest is not None
        chk = self._gnss.check_clock(t_ns, w.newest - self._buffer.delay_ns, stop_on_alarm=self.tracking)
        self.counters.gnss_clock_mismatch += chk.ahead
        self.counters.gnss_late += chk.behind
        if w.hold_since is not None and chk.newest_good_ns is not None and chk.newest_good_ns >= w.hold_since:
            w.hold_since = None
        for offset in chk.alarms_ns:
            w.clock_alarm(offset, self.state, chk.stopped)
        if chk.stopped:
            self._count_reset()
            self._gnss.mismatch_run, self._gnss.mismatch_s = 3, chk.alarms_ns[-1] / NS
        return chk.ok

    def _reset_for_jump(self, topic: str, old_ns: int, new_ns: int) -> None:
        self._watch.jump(topic, old_ns, new_ns, self.state, self.tracking)
        self._count_reset()

    def _count_reset(self) -> None:
        self.counters.time_jump_resets += 1
        self.reset()

    # ------------------------------------------------------------------ the event loop

    def _bound_buffer_before_tracking(self, newest_raw: int) -> None:
        """Without GNSS (waiting) or with an alignment window that stopped growing, keep
        only the last init_max_s of IMU: memory stays bounded whatever the input."""
        cut = newest_raw - int((self.cfg.live.alignment.max_s + 1.0) * NS)
        win = self._window
        if win.active and win.epochs and win.epochs[0][0] + self._buffer.delay_ns < cut:
            win.clear()  # the window would lose its start: begin a new one
        self._buffer.prune_before(cut)

    def _rebuild_output(self) -> None:
        s = self._session
        assert s.kf is not None
        self._output.rebuild(s.kf, s.params(s.kf.pose.translation()), s.s_hat, self.state)

    def _advance(self) -> None:
        """Release buffered GNSS epochs and create keyframes up to the watermark."""
        newest = self._watch.newest
        if newest is None or self.frame is None:
            return
        wm = newest - self._buffer.delay_ns - self._gnss.reorder_ns
        if self.state == ALIGNING:
            self._align(wm)
            if self.state != TRACKING:
                return
        s = self._session
        if s.kf is None:
            return
        while (nxt := self._gnss.next_keyframe(s.kf.t_ns, wm, self._kf_period_ns, self.counters)) is not None:
            self._keyframe(*nxt)
        if self.tracking:
            last = self._last_gnss_ns if self._last_gnss_ns is not None else s.kf.t_ns
            self.state = DEAD_RECKONING if newest - self._buffer.delay_ns - last > self.outage_ns() else TRACKING

    def _align(self, wm: int) -> None:
        """Feed the alignment window; once it is accepted, start the smoother at its first
        epoch and catch up over the buffered data (the window's later epochs back in the queue)."""
        assert self.frame is not None
        s = self._session
        init = self._window.advance(self._gnss, wm, self.frame.origin_lla, s.l_imu_gnss)
        if init is None:
            return
        cov = np.zeros((s.dim, s.dim))
        cov[0:16, 0:16] = init.cov
        if s.est_lever:
            cov[16:19, 16:19] = s.l_var
        s.start(init.t_ns, init.pose, init.v_map, init.bias, init.scale, cov)
        self._rebuild_output()
        for e in init.epochs:
            self._gnss.push(e[0], e[1], e[3], FIXED)
        self._last_gnss_ns = init.t_ns
        self._window.clear()
        self.state = TRACKING
        self._advance()

    def _keyframe(self, t_new: int, epoch: GnssEpoch | None) -> None:
        """Add the keyframe at physical t_new (with the GNSS epoch if given) and update."""
        from gtsam.symbol_shorthand import V, X

        wall0, cpu0 = time.perf_counter(), time.thread_time()
        s, c = self._session, self.counters
        pred = s.predict(t_new)
        factors = []
        if self._vehicle is not None:
            k1 = pred.kf.index + 1
            f = self._vehicle.factor(X(k1), V(k1), t_new, pred.nav, pred.kf.bias, self._output.inv_scale, s.w_ie)
            if f is not None:
                factors.append(f)
                c.nhc_factors += 1
        if self._standstill is not None:
            f = self._standstill.factor(X(pred.kf.index + 1), V(pred.kf.index + 1), t_new, pred.nav, pred.kf.bias,
                                        self._output.inv_scale, s.w_ie)
            if f is not None:
                factors.append(f)
        nis, used = float("nan"), None
        if epoch is not None:
            enu = epoch[2]
            verdict, nis, cov_g = self._gate.check(t_new, pred, s.l_imu_gnss, enu, epoch[3])
            c.gnss_rejected += verdict == REJECTED
            c.gnss_forced += verdict == FORCED
            if verdict != REJECTED:
                c.gnss_used += 1
                self._last_gnss_ns = t_new
                used = (enu, cov_g)
        ok = s.update(pred, factors, used)
        c.keyframes += 1
        est = self._delay.take_pending() if ok else None
        if est is not None:
            if self._delay.differs(est, self.delay_s):
                self._apply_timing(est)
            else:
                self._delay.timing = est
        elif ok and s.restart_due():
            s.restart()
            self._rebuild_output()
        self._rebuild_output()
        self.keyframe_log.append(KeyframeRecord(t_new, time.perf_counter() - wall0, used is not None, nis,
                                                time.thread_time() - cpu0))

    def _apply_timing(self, est: TimingEstimate) -> None:
        """Switch to a new IMU delay; restart with the attitude advanced by omega * (new - old delay)."""
        old_delay = self._buffer.delay_ns
        self._buffer.delay_ns = int(round(est.delay_s * NS))
        self._delay.timing = est
        self.counters.timing_updates += 1
        kf = self._session.kf
        if kf is None or self._session.smoother is None:
            return
        omega = np.asarray(self._output.gyr, dtype=float) - kf.bias.gyroscope()
        self._session.retime((self._buffer.delay_ns - old_delay) / NS, omega, est.delay_sigma_s)
        self._rebuild_output()
