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
(:class:`~kls_fusion.live.imu_timing.ReversalCalibrator`) and the input clocks
(:class:`~kls_fusion.live.stamp_watch.StampWatch`).  It owns the state machine (waiting,
aligning, tracking, dead reckoning), the event loop that turns buffered input into
keyframes, the resets, and the reports (:meth:`LiveEngine.health`,
:meth:`LiveEngine.not_aligned_reason`).
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.geometry.earth import earth_rate_enu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.live.alignment import AlignmentResult
from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.gnss import FIXED, FLOAT, FORCED, REJECTED, GnssGate, GnssQueue, antenna_nis, classify_fixes
from kls_fusion.live.head_angle import HeadAngleTrack, base_from_imu
from kls_fusion.live.imu_buffer import NS, ImuBuffer, ImuNoise
from kls_fusion.live.imu_timing import ReversalCalibrator, TimingEstimate
from kls_fusion.live.propagation import LivePose, OutputPropagator
from kls_fusion.live.smoother import SmootherSession
from kls_fusion.live.stamp_watch import StampWatch
from kls_fusion.live.vehicle_constraint import VehicleConstraint
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples

__all__ = ["LiveEngine", "LivePose", "EngineCounters", "KeyframeRecord", "STATE_CODES", "WAITING", "ALIGNING",
           "TRACKING", "DEAD_RECKONING"]

WAITING = "waiting"  # no usable GNSS yet
ALIGNING = "aligning"
TRACKING = "tracking"
DEAD_RECKONING = "dead_reckoning"  # tracking without accepted GNSS for > live.outage_s (>= 2.5 GNSS periods)
STATE_CODES = {WAITING: 0, ALIGNING: 1, TRACKING: 2, DEAD_RECKONING: 3}


def _gtsam() -> Any:
    import gtsam

    return gtsam


@dataclass
class EngineCounters:
    """Event counts since the engine started."""

    imu: int = 0
    imu_late: int = 0
    imu_duplicate: int = 0
    imu_out_of_order: int = 0
    imu_gaps: int = 0
    gnss: int = 0
    gnss_used: int = 0
    gnss_rejected: int = 0
    gnss_forced: int = 0
    gnss_late: int = 0
    gnss_low_quality: int = 0
    gnss_skipped: int = 0
    encoder: int = 0
    keyframes: int = 0
    restarts: int = 0
    update_failures: int = 0
    alignments: int = 0
    alignment_attempts: int = 0
    time_jump_resets: int = 0
    gnss_clock_mismatch: int = 0
    timing_updates: int = 0
    nhc_factors: int = 0


@dataclass
class KeyframeRecord:
    """One smoother update: physical time, wall duration (s), whether it carried a GNSS factor,
    the GNSS innovation chi^2, and the update's CPU time in this thread (s; unlike the wall
    time not inflated by other processes on a loaded machine)."""

    t_ns: int
    duration_s: float
    gnss: bool
    nis: float = float("nan")
    cpu_s: float = float("nan")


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
        self.cfg = cfg
        self.auto_update = auto_update
        live, imu = cfg.live, cfg.imu
        for key, value in (("keyframe_rate_hz", live.keyframe_rate_hz), ("lag_s", live.lag_s),
                           ("max_time_jump_s", live.max_time_jump_s)):
            if value <= 0:
                raise ConfigError(f"config key 'live.{key}' must be positive, got {value}")
        self._kf_period_ns = int(NS / live.keyframe_rate_hz)
        # timing model: physical = stamp - delay; gyro corrected = gyro / (1 + prior scale)
        given = list(getattr(imu, "gyro_scale_prior_ppm", []) or [])
        prior_ppm = np.asarray(given, dtype=float) if len(given) == 3 else np.zeros(3)
        self._buffer = ImuBuffer(int(round(imu.delay_s * NS)), 1.0 / (1.0 + prior_ppm * 1e-6))
        self.counters = EngineCounters()
        noise = ImuNoise.from_config(cfg)
        self._session = SmootherSession(gtsam, cfg, self._buffer, noise, self.counters)
        self._scale_sigma = self._session.scale_sigma
        prior = np.concatenate([self._session.bias_prior_sigma, [self._scale_sigma]])
        self._window = AlignmentWindow(gtsam, cfg, self._buffer, noise, prior, self.counters)
        self._output = OutputPropagator(gtsam, self._buffer)
        self._head = HeadAngleTrack()
        self._gnss = GnssQueue(int(live.reorder_buffer_s * NS))
        self._gate = GnssGate(live.gnss_gate_chi2, live.gnss_reset_s)
        self._vehicle = VehicleConstraint(cfg) if live.nhc_enabled else None  # keys validated on config load
        self._watch = StampWatch(int(live.reorder_buffer_s * NS), int(live.max_time_jump_s * NS))
        self._encoder_offset = math.radians(cfg.extrinsics.encoder_offset_deg)
        self._l_base_imu = np.asarray(cfg.extrinsics.l_base_imu, dtype=float)  # imu origin, imu axes
        origin = origin_lla if origin_lla is not None else (cfg.frame.origin_lla or None)
        self.frame: LocalFrame | None = None
        if origin is not None:
            self._set_frame(LocalFrame(origin))
        self.timing: TimingEstimate | None = None
        self._timing_pending: TimingEstimate | None = None
        self._calibrator = self._new_calibrator()
        self.events: deque[str] = deque(maxlen=200)  # warnings in words (time jumps, clock mismatch)
        self.time_jumps: list[dict[str, Any]] = []
        self.state = WAITING
        self.keyframe_log: deque[KeyframeRecord] = deque(maxlen=200_000)
        self._last_gnss_ns: int | None = None

    def _new_calibrator(self) -> ReversalCalibrator | None:
        est = self.cfg.live.estimate_imu_timing
        return ReversalCalibrator(max_scale_error=3.0 * self._scale_sigma) if est else None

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

    def add_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> LivePose | None:
        """One IMU sample (raw stamp int ns, rad/s, m/s^2 in imu axes) -> the pose at it, or None.

        None while waiting/aligning, and for samples that arrive late or out of order
        (those are inserted into the window when still possible; the next pose includes them).
        """
        t_ns = int(t_ns)
        self.counters.imu += 1
        g = np.asarray(gyro, dtype=float)
        a = np.asarray(accel, dtype=float)
        if self._calibrator is not None:
            self._calibrator.add_imu(t_ns, float(g[2]))
        w = self._watch
        if w.newest is not None and t_ns <= w.newest:
            if w.is_behind(t_ns):
                run = w.backward(t_ns, g, a, self.counters)
                if run is not None:  # a clock that jumped back: reset, the run is the new start
                    self._time_jump("IMU", w.newest, run[0][0])
                    for t, gg, aa in run:
                        self.add_imu(t, gg, aa)
                    return None
            self._late_imu(t_ns, g, a)
            return None
        w.forward()
        if w.newest is not None and t_ns - w.newest > w.max_jump_ns:
            self._time_jump("IMU", w.newest, t_ns)
        if self._session.epoch_ns is None:
            self._session.epoch_ns = t_ns
        if w.first is None:
            w.first = t_ns
        if w.newest is not None and t_ns - w.newest > NS // 2:
            self.counters.imu_gaps += 1
        if w.newest is not None and t_ns - w.newest > w.reorder_ns:
            self._imu_gap(w.newest, t_ns, g)
            if w.newest is None:  # the gap reset the engine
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

    @property
    def tracking(self) -> bool:
        """Tracking or dead reckoning: poses are published."""
        return self.state in (TRACKING, DEAD_RECKONING)

    def update(self) -> int:
        """Release buffered GNSS epochs, align or add keyframes up to the watermark and run
        the smoother; returns the number of keyframes added."""
        before = self.counters.keyframes
        self._advance()
        return self.counters.keyframes - before

    def add_imu_batch(self, imu: ImuSamples) -> PoseSamples:
        """Feed many samples; the poses produced (one per accepted in-order sample)."""
        t_out, p_out, q_out = [], [], []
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
        n = len(fixes)
        if n == 0:
            return
        c = self.counters
        c.gnss += n
        quality, cov = classify_fixes(fixes, self.cfg.gnss)
        usable = (quality == FIXED) | (quality == FLOAT)
        c.gnss_low_quality += int(n - usable.sum())
        if not usable.any():
            return
        if self.frame is None:
            if not (quality == FIXED).any():
                c.gnss_low_quality += int(usable.sum())
                return
            self._set_frame(LocalFrame(fixes.lla[int(np.flatnonzero(quality == FIXED)[0])]))
        if self._watch.newest is not None:
            usable = usable & self._clock_check(fixes.t_ns)
            if not usable.any():
                return
        assert self.frame is not None
        enu = self.frame.lla_to_enu(fixes.lla[usable])
        self._gnss.note_stamps(fixes.t_ns[usable].tolist())
        kf = self._session.kf
        for t, e, cv, q in zip(fixes.t_ns[usable].tolist(), enu, cov[usable], quality[usable].tolist()):
            if kf is not None and t <= kf.t_ns:
                c.gnss_late += 1
                continue
            self._gnss.push(t, e, cv, q)
        self._gnss.bound()  # a bounded buffer even if the IMU never comes
        if self.state == WAITING:
            self.state = ALIGNING

    def add_frame_angles(self, angles: FrameAngles) -> None:
        """Encoder angles of the head (rad, may wrap at +-pi); stamps are physical time."""
        for t, ang in zip(angles.t_ns.tolist(), angles.angle.tolist()):
            self.counters.encoder += 1
            if self._calibrator is not None:
                self._calibrator.add_encoder(t, ang)
            self._head.add(t, ang)
        est = self._calibrator.poll() if self._calibrator is not None else None
        if est is None:
            return
        if self._session.kf is not None:
            self._timing_pending = est  # applied after the next keyframe
            return
        if self._timing_differs(est):
            self._apply_timing(est)
            self._window.clear()  # restart the alignment window with the new timing
        self.timing = est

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
        ang = self._head.angle_at(pose.t_ns)
        if ang is None:
            return None
        R_map_imu = pose.R_map_imu
        return pose.p - R_map_imu @ self._l_base_imu, R_map_imu @ base_from_imu(ang + self._encoder_offset).T

    # ------------------------------------------------------------------ time jumps, reset

    def _late_imu(self, t_ns: int, g: np.ndarray, a: np.ndarray) -> None:
        """A sample not newer than the newest: inserted when newer than the last keyframe (or
        the alignment window's end), else dropped; counted either way."""
        c = self.counters
        if t_ns == self._watch.newest:
            c.imu_duplicate += 1
            return
        kf = self._session.kf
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
        """An IMU gap longer than the reorder buffer (shorter than live.max_time_jump_s).

        Tracking, it is bridged by interpolation and the output holds until a GNSS fix after
        it agrees with the IMU's stamps; a turn of more than 45 deg across it cannot be
        bridged: reset (docs/live_engine.md, "Time jumps").  Aligning, the window restarts."""
        turn, text = self._watch.gap_turn(newest, t_ns, g, self._buffer.last_gyro())
        if self.tracking:
            if turn > 45.0:
                self.events.append(text)
                self._record_jump("IMU", newest, t_ns, gap=True)
                self.reset()
                return
            self._watch.hold_since = t_ns - self._buffer.delay_ns
        elif self.state == ALIGNING and self._window.active:
            self._window.clear()

    def _clock_check(self, t_ns: np.ndarray) -> np.ndarray:
        """Mask of GNSS stamps within live.reorder_buffer_s of the newest IMU stamp (physical
        time).  The others are dropped (ahead: gnss_clock_mismatch; behind: gnss_late); three
        in a row make a warning, and a reset when tracking: the clocks disagree."""
        newest = self._watch.newest
        assert newest is not None
        chk = self._gnss.check_clock(t_ns, newest - self._buffer.delay_ns, stop_on_alarm=self.tracking)
        self.counters.gnss_clock_mismatch += chk.ahead
        self.counters.gnss_late += chk.behind
        hold = self._watch.hold_since
        if hold is not None and chk.newest_good_ns is not None and chk.newest_good_ns >= hold:
            self._watch.hold_since = None
        for dd in chk.alarms_ns:
            self._warn(f"GNSS stamps {abs(dd) / NS:.3f} s {'ahead of' if dd > 0 else 'behind'} the newest "
                       f"IMU stamp for 3 fixes (limit live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} "
                       "s): the clocks disagree or a sensor stalled; such fixes are dropped"
                       + ("; engine reset" if chk.stopped else ""))
            if chk.stopped:
                self.time_jumps.append({"topic": "GNSS", "from_s": newest / NS, "to_s": newest / NS,
                                        "jump_s": dd / NS, "state": self.state})
                self.counters.time_jump_resets += 1
                self.reset()
                self._gnss.mismatch_run, self._gnss.mismatch_s = 3, dd / NS
        return chk.ok

    def _warn(self, text: str) -> None:
        t = self._watch.newest
        self.events.append(text if t is None else f"at IMU stamp {t / NS:.3f} s: {text}")

    def _record_jump(self, topic: str, old_ns: int, new_ns: int, gap: bool = False) -> None:
        entry: dict[str, Any] = {"topic": topic, "from_s": old_ns / NS, "to_s": new_ns / NS,
                                 "jump_s": (new_ns - old_ns) / NS, "state": self.state}
        if gap:
            entry["gap"] = True
        self.time_jumps.append(entry)
        self.counters.time_jump_resets += 1

    def _time_jump(self, topic: str, old_ns: int, new_ns: int) -> None:
        """Stamps of ``topic`` jumped from old_ns to new_ns: warn, count, reset."""
        dt = (new_ns - old_ns) / NS
        limit = (f"the reorder buffer live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} s" if dt < 0
                 else f"live.max_time_jump_s {self.cfg.live.max_time_jump_s:g} s")
        self.events.append(f"{topic} stamps jumped {'back' if dt < 0 else 'forward'} {abs(dt):.3f} s at stamp "
                           f"{old_ns / NS:.3f} s (beyond {limit}): engine reset"
                           + (", aligning again" if self.tracking else ""))
        self._record_jump(topic, old_ns, new_ns)
        self.reset()

    def reset(self) -> None:
        """Forget the inputs and the smoother (a time jump): waiting for GNSS and aligning
        again.  Kept: the map frame, the IMU delay, the lever arm estimate, counters and events."""
        self.state = WAITING
        self._buffer.clear()
        self._watch.clear()
        self._gnss.clear()
        self._gate.clear()
        self._head.clear()
        self._session.clear()
        self._output.clear()
        self._last_gnss_ns = None
        self._timing_pending = None
        if self._calibrator is not None:
            self._calibrator = self._new_calibrator()
        self._window.reset("reset after a time jump; no GNSS fix since")

    # ------------------------------------------------------------------ reports

    @property
    def gnss_clock_disagrees(self) -> bool:
        """The last three or more GNSS fixes were dropped for stamps off the IMU's."""
        return self._gnss.mismatch_run >= 3

    def not_aligned_reason(self) -> str | None:
        """Why the engine is not tracking, in words with numbers (None while tracking)."""
        if self.tracking:
            return None
        c, w, win = self.counters, self._watch, self._window
        since = f" since the reset at stamp {self.time_jumps[-1]['to_s']:.3f} s" if self.time_jumps else ""
        head = f"not aligned after {w.elapsed_s():.1f} s of IMU{since}: "
        period = self.gnss_period_s()
        rate = f" at {1.0 / period:.1f} Hz GNSS" if math.isfinite(period) and period > 0 else ""
        if w.newest is None:
            return head + "no IMU sample" + (f" ({c.gnss} GNSS fixes received)" if c.gnss else "")
        if c.gnss == 0:
            return head + "no GNSS fix received"
        if self._gnss.mismatch_run > 0:
            off = self._gnss.mismatch_s
            return head + (f"the GNSS stamps are {abs(off):.3f} s {'ahead of' if off > 0 else 'behind'} the IMU's "
                           f"(limit live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} s); "
                           f"{c.gnss_clock_mismatch + c.gnss_late} fixes dropped")
        if self.frame is None:
            return head + (f"none of {c.gnss} GNSS fixes is fixed (status >= gnss.fixed_min_status and sigma "
                           "<= gnss.fixed_max_sigma_h) to place the map origin; set frame.origin_lla")
        if c.gnss_low_quality >= c.gnss and self.state == WAITING:
            return head + f"none of {c.gnss} GNSS fixes is usable (single or no fix)"
        if not win.tried:
            n = len(win.epochs)
            span = (win.epochs[-1][0] - win.epochs[0][0]) / NS if n else 0.0
            extra = f"; {win.no_imu} fixes older than the first IMU sample" if win.no_imu else ""
            return head + (f"the alignment window holds {n} usable GNSS epochs over {span:.1f} s{rate} "
                           f"(needs 4 and live.init_min_s {self.cfg.live.init_min_s:g} s{extra})")
        return head + win.status

    def gnss_period_s(self) -> float:
        """Median interval of the recent usable GNSS epochs (s; nan before two)."""
        return self._gnss.period_s()

    def outage_ns(self) -> int:
        """Time without accepted GNSS after which the state is dead reckoning: live.outage_s,
        and at least 2.5 GNSS periods (a 1 Hz receiver is not in an outage between epochs)."""
        period = self.gnss_period_s()
        return int(max(self.cfg.live.outage_s, 2.5 * period if math.isfinite(period) else 0.0) * NS)

    def smoother_size(self) -> tuple[int, int]:
        """(factor slots, values) held by the smoother now (0, 0) before it starts."""
        return self._session.size()

    def health(self) -> dict[str, Any]:
        """A flat summary for /diagnostics and replay reports."""
        slots, values = self.smoother_size()
        h: dict[str, Any] = {"state": self.state, "factor_slots": slots, "values": values}
        h.update(self.counters.__dict__)
        s, last, newest = self._session, self._output.last_pose, self._watch.newest
        if last is not None and newest is not None:
            cov = last.cov
            h["sigma_position_m"] = float(math.sqrt(max(cov[0, 0] + cov[1, 1] + cov[2, 2], 0.0)))
            h["sigma_heading_deg"] = math.degrees(math.sqrt(max(cov[5, 5], 0.0)))
            newest_phys = newest - self._buffer.delay_ns
            h["gnss_age_s"] = (newest_phys - self._last_gnss_ns) / NS if self._last_gnss_ns else float("inf")
        h["imu_delay_s"] = self.delay_s
        h["gyro_z_scale"] = float((1.0 + s.s_hat) / self._buffer.inv_scale[2])
        h["gyro_z_scale_sigma_ppm"] = float(math.sqrt(max(s.s_var, 0.0)) * 1e6)
        h["l_gnss"] = [round(float(x), 4) for x in s.l_imu_gnss]
        h["l_gnss_sigma_m"] = float(math.sqrt(max(np.trace(s.l_var) / 3.0, 0.0)))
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

    # ------------------------------------------------------------------ the event loop

    def _bound_buffer_before_tracking(self, newest_raw: int) -> None:
        """Without GNSS (waiting) or with an alignment window that stopped growing, keep
        only the last init_max_s of IMU: memory stays bounded whatever the input."""
        cut = newest_raw - int((self.cfg.live.init_max_s + 1.0) * NS)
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
        if self._session.kf is None:
            return
        heap, period = self._gnss.heap, self._kf_period_ns
        while True:
            kf_t = self._session.kf.t_ns
            while heap and heap[0][0] <= kf_t:
                self._gnss.pop()
                self.counters.gnss_late += 1
            if heap and heap[0][0] <= wm:
                t_g = heap[0][0]
                if t_g - kf_t < period // 2:
                    self._gnss.pop()
                    self.counters.gnss_skipped += 1
                    continue
                if t_g <= kf_t + (3 * period) // 2:
                    _, _, enu, cov_g, _ = self._gnss.pop()
                    self._keyframe(t_g, (enu, cov_g))
                    continue
            if wm >= kf_t + (3 * period) // 2:
                self._keyframe(kf_t + period, None)
                continue
            break
        if self.tracking:
            newest_phys = newest - self._buffer.delay_ns
            last = self._last_gnss_ns if self._last_gnss_ns is not None else self._session.kf.t_ns
            self.state = DEAD_RECKONING if newest_phys - last > self.outage_ns() else TRACKING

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

    def _keyframe(self, t_new: int, gnss: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Add keyframe k+1 at physical t_new (with the GNSS epoch (ENU, cov) if given) and update."""
        from gtsam.symbol_shorthand import V, X

        wall0, cpu0 = time.perf_counter(), time.thread_time()
        s, c = self._session, self.counters
        pred = s.predict(t_new)
        factors = []
        if self._vehicle is not None:
            k1 = pred.kf.index + 1
            f = self._vehicle.factor(X(k1), V(k1), t_new, pred.nav, pred.kf.bias, self._head, self._buffer,
                                     self._output.inv_scale, s.w_ie)
            if f is not None:
                factors.append(f)
                c.nhc_factors += 1
        nis, used = float("nan"), None
        if gnss is not None:
            enu, cov_g = gnss
            R_pred = pred.nav.attitude().matrix()
            nis = antenna_nis(pred.pose_cov(), R_pred, pred.nav.position(), s.l_imu_gnss, enu, cov_g)
            verdict, cov_g = self._gate.decide(t_new, nis, cov_g)
            if verdict == REJECTED:
                c.gnss_rejected += 1
            else:
                if verdict == FORCED:
                    c.gnss_forced += 1
                c.gnss_used += 1
                self._last_gnss_ns = t_new
                used = (enu, cov_g)
        ok = s.update(pred, factors, used)
        c.keyframes += 1
        if ok:
            live = self.cfg.live
            if self._timing_pending is not None:
                est, self._timing_pending = self._timing_pending, None
                if self._timing_differs(est):
                    self._apply_timing(est)
                else:
                    self.timing = est
            elif (live.restart_keyframes > 0 and s.kf_since_restart >= live.restart_keyframes) or (
                s.kf_since_restart % 64 == 0 and s.smoother.getFactors().size() > live.max_factor_slots
            ):
                s.restart()
                self._rebuild_output()
        self._rebuild_output()
        self.keyframe_log.append(KeyframeRecord(t_new, time.perf_counter() - wall0, used is not None, nis,
                                                time.thread_time() - cpu0))

    def _timing_differs(self, est: TimingEstimate) -> bool:
        return abs(est.delay_s - self.delay_s) > max(3.0 * est.delay_sigma_s, 5e-5)

    def _apply_timing(self, est: TimingEstimate) -> None:
        """Switch to a new IMU delay; restart with the attitude advanced by omega * (new - old delay)."""
        old_delay = self._buffer.delay_ns
        self._buffer.delay_ns = int(round(est.delay_s * NS))
        self.timing = est
        self.counters.timing_updates += 1
        kf = self._session.kf
        if kf is None or self._session.smoother is None:
            return
        omega = np.asarray(self._output.gyr, dtype=float) - kf.bias.gyroscope()
        self._session.retime((self._buffer.delay_ns - old_delay) / NS, omega, est.delay_sigma_s)
        self._rebuild_output()
