"""The live engine: a GTSAM fixed-lag smoother over IMU keyframes with GNSS lever-arm factors.

Fed with plain containers (no ROS): ``add_imu`` per sample (returns the propagated pose of
``imu`` in ``map`` at that sample), ``add_gnss`` (NavSatFix batches), ``add_frame_angles``
(encoder).  Everything inside is int64 nanoseconds of *physical* time (IMU stamp minus
the IMU delay); the maths uses float64 seconds relative to the first IMU stamp.  The model,
the initialisation, time jumps, timing, bounded memory and the vehicle constraint are
described in docs/live_engine.md.

:class:`LiveEngine` coordinates the parts of kls_fusion.live, each in its own module (the
table in docs/live_engine.md): it owns the state machine (:mod:`~kls_fusion.live.states`), the
event loop that turns buffered input into keyframes, and the resets; the keyframe step, the
checks of input out of line and the reports are parts of their own
(:mod:`~kls_fusion.live.keyframe_step`, :mod:`~kls_fusion.live.input_checks`,
:mod:`~kls_fusion.live.reports`).
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.geometry.earth import earth_rate_enu
from kls_fusion.geometry.head import head_model
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.live import reports
from kls_fusion.live.alignment import AlignmentResult
from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.counters import EngineCounters, KeyframeRecord
from kls_fusion.live.gnss import FIXED, FLOAT, GnssGate, GnssQueue, classify_fixes
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import NS, ImuBuffer, ImuNoise
from kls_fusion.live.imu_timing import DelayTracker, TimingEstimate
from kls_fusion.live.input_checks import InputChecks
from kls_fusion.live.keyframe_step import KeyframeStep
from kls_fusion.live.propagation import LivePose, OutputPropagator
from kls_fusion.live.smoother import SmootherSession
from kls_fusion.live.stamp_watch import StampWatch
from kls_fusion.live.standstill import StandstillFactor
from kls_fusion.live.states import ALIGNING, DEAD_RECKONING, PUBLISHING, STATE_CODES, TRACKING, WAITING
from kls_fusion.live.vehicle_constraint import VehicleConstraint
from kls_fusion.types import FrameAngles, GnssFixes

__all__ = ["LiveEngine", "LivePose", "EngineCounters", "KeyframeRecord", "STATE_CODES", "WAITING", "ALIGNING",
           "TRACKING", "DEAD_RECKONING"]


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
        live = cfg.live
        for key in ("keyframe_rate_hz", "lag_s", "max_time_jump_s"):
            if getattr(live, key) <= 0:
                raise ConfigError(f"config key 'live.{key}' must be positive, got {getattr(live, key)}")
        self._kf_period_ns = int(NS / live.keyframe_rate_hz)
        self._buffer = ImuBuffer.from_config(cfg.imu)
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
        self._watch = StampWatch(live.reorder_buffer_s, live.max_time_jump_s)
        self._checks = InputChecks(self._buffer, self._watch, self._gnss, self._window, self.counters)
        origin = origin_lla if origin_lla is not None else (cfg.frame.origin_lla or None)
        self.frame: LocalFrame | None = None
        if origin is not None:
            self._set_frame(LocalFrame(origin))
        self._delay = DelayTracker(live.estimate_imu_timing, 3.0 * s.scale_sigma)
        vehicle = VehicleConstraint(cfg, self._head, self._buffer) if live.nhc.enabled else None
        standstill = StandstillFactor(cfg, self._head, self._buffer) if cfg.standstill.enabled else None
        self._step = KeyframeStep(s, self._output, self._buffer, self._delay,
                                  GnssGate(live.gnss.gate_chi2, live.gnss.reset_s), vehicle, self.counters,
                                  standstill)
        self.keyframe_log: deque[KeyframeRecord] = self._step.log
        self.state = WAITING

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
        return self.state in PUBLISHING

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
                kf = self._session.kf
                if self._checks.late_imu(t_ns, g, a, None if kf is None else kf.t_ns, self.state) and self.tracking:
                    self._step.rebuild_output(self.state)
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
            if self._checks.imu_gap(w.newest, t_ns, g, self.state):
                self._count_reset()
        if w.newest is None:  # the first sample since the (re)start
            self._session.epoch_ns = w.first = t_ns
        self._buffer.append(t_ns, g, a)
        w.newest = t_ns
        if self._session.kf is None and len(self._buffer) % 1024 == 0:
            self._checks.bound_before_tracking(t_ns, self.cfg.live.alignment.max_s)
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
            ok, stop_s = self._checks.gnss_clock(fixes.t_ns, self.state)
            if stop_s is not None:  # the clocks disagree while tracking
                self._count_reset()
                self._gnss.mismatch_run, self._gnss.mismatch_s = 3, stop_s
            usable = usable & ok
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
        if est is not None and self._step.new_timing(est, self.state):
            self._window.clear()  # restart the alignment window with the new timing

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
        for part in (self._buffer, self._watch, self._gnss, self._step, self._head, self._session, self._output,
                     self._delay):
            part.clear()
        self._window.reset("reset after a time jump; no GNSS fix since")

    # ------------------------------------------------------------------ reports

    def not_aligned_reason(self) -> str | None:
        """Why the engine is not tracking, in words with numbers (None while tracking)."""
        return reports.not_aligned_reason(self.state, self.counters, self._watch, self._gnss, self._window,
                                          has_frame=self.frame is not None, reorder_s=self.cfg.live.reorder_buffer_s)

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
        """A flat summary for /diagnostics and replay reports (:func:`kls_fusion.live.reports.health`)."""
        return reports.health(self.state, self.counters, self._session, self._output, self._watch, self._buffer,
                              self._gnss, self._step, self.timing, self.not_aligned_reason(), self.align_status)

    def drain_keyframe_log(self) -> list[KeyframeRecord]:
        out = list(self.keyframe_log)
        self.keyframe_log.clear()
        return out

    # ------------------------------------------------------------------ resets and the event loop

    def _reset_for_jump(self, topic: str, old_ns: int, new_ns: int) -> None:
        self._watch.jump(topic, old_ns, new_ns, self.state, self.tracking)
        self._count_reset()

    def _count_reset(self) -> None:
        self.counters.time_jump_resets += 1
        self.reset()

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
            self._step.add(*nxt, self.state)
        if self.tracking:
            last = self._step.last_gnss_ns if self._step.last_gnss_ns is not None else s.kf.t_ns
            self.state = DEAD_RECKONING if newest - self._buffer.delay_ns - last > self.outage_ns() else TRACKING

    def _align(self, wm: int) -> None:
        """Feed the alignment window; once it is accepted, start the smoother at its first
        epoch and catch up over the buffered data (the window's later epochs back in the queue)."""
        assert self.frame is not None
        s = self._session
        init = self._window.advance(self._gnss, wm, self.frame.origin_lla, s.l_imu_gnss)
        if init is None:
            return
        self._step.start(init, self.state)
        for e in init.epochs:
            self._gnss.push(e[0], e[1], e[3], FIXED)
        self._window.clear()
        self.state = TRACKING
        self._advance()
