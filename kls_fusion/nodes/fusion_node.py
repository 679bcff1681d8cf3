"""The live fusion node: sensor topics in; Odometry, TF (REP-105), path, fix, datum, diagnostics out.

Thin logic against :class:`~kls_fusion.transport.base.Transport`: converts messages at the
edge (msg_adapters), calls :class:`~kls_fusion.live.engine.LiveEngine`, publishes.

* subscribes ``topics.imu`` (raw CDR, decoded here without deserialization; queue
  ``ros.imu_queue_depth``), ``topics.gnss``, ``topics.frame_angle`` (JointState, joint
  ``topics.frame_joint_name``) and ``topics.points`` (counted for the diagnostics only);
* publishes per IMU sample ``nav_msgs/Odometry`` on ``ros.odometry_topic`` (frame
  ``ros.map_frame``, child ``ros.base_link_frame`` or ``ros.imu_frame`` by
  ``ros.odometry_child``; pose covariance about the map axes, twist and its covariance in
  the child frame); at ``live.publish_rate_hz`` (0 = per sample) ``/tf`` map -> odom ->
  base_link (map -> base_link when ``ros.odom_frame`` is empty) and base_link -> imu (the
  head at the encoder angle; :mod:`kls_fusion.io.ros_frames`), unless ``ros.publish_tf`` is
  false, and the fused ``sensor_msgs/NavSatFix`` of the Odometry's child on
  ``ros.fix_topic``; ``/tf_static`` (transient local) imu -> scanner and imu -> gnss,
  published again when the engine's lever-arm estimate moves by more than 1 mm; the datum
  (map origin) latched on ``ros.datum_topic``; the path every ``path_decimation``-th tf pose
  (at most ``live.path.max_poses``) once a second; ``/diagnostics`` at
  ``live.diagnostics_rate_hz`` (see :meth:`FusionNode.diagnostics`).  Output names without a
  leading '/' are relative to the node's namespace.
* services ``~/reset`` (std_srvs/Trigger: forget inputs and smoother, align again) and
  ``~/set_datum`` (robot_localization/SetDatum, a geographic_msgs/GeoPose: new map origin,
  engine restarted);
* the node clock going back (a bag replayed again under ``use_sim_time``) or IMU stamps
  jumping back resets the engine with a WARN; state changes and alignment are INFO lines;
  rejected, late and dropped samples and gaps are WARN lines at most every 10 s per kind.

``main()`` is the ROS 2 entry point (``ros2 run kls_fusion fusion_node``), ``run_dds`` the
same node over plain DDS (``kls-fusion node fusion --transport dds --config FILE``).
"""
from __future__ import annotations

import struct
import sys
import time
from collections import deque
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.geometry.so3 import matrix_to_quat
from kls_fusion.io import ros_frames as F
from kls_fusion.transport.base import DEFAULT_QOS, LATCHED_QOS, QosProfile, Transport
from kls_fusion.transport.services import SET_DATUM, TRIGGER
from msg_adapters.raw import imu_from_cdr

IMU_TYPE = "sensor_msgs/msg/Imu"
NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
DIAGNOSTICS_TOPIC = "/diagnostics"
WARN_PERIOD_NS = 10_000_000_000  # throttled warnings: at most one per kind in this time
CLOCK_BACK_NS = 1_000_000_000  # the node clock going back by more: a replay restarted, engine reset
# engine counters whose increase is a throttled warning: counter -> what it means
WARN_COUNTERS = {
    "imu_late": "IMU samples too late for the smoother window, dropped",
    "imu_out_of_order": "IMU samples out of order (reordered)",
    "imu_gaps": "IMU gaps over 0.5 s",
    "gnss_rejected": "GNSS fixes rejected by the innovation gate (live.gnss.gate_chi2)",
    "gnss_late": "GNSS fixes too late or behind the IMU stamps, dropped",
    "gnss_clock_mismatch": "GNSS fixes ahead of the IMU stamps, dropped",
    "update_failures": "smoother updates that failed (restarted from the marginal)",
}


class FusionNode:
    """The node logic; ``transport`` provides pub/sub, clock, timers and services."""

    def __init__(self, transport: Transport, cfg: Config) -> None:
        F.check_frames(cfg)
        self.t = transport
        self.cfg = cfg
        self._types = transport.types
        tp, ros = cfg.topics, cfg.ros
        self.engine = self._new_engine(None)
        self.pub_odom = transport.create_publisher(ros.odometry_topic, ODOMETRY_TYPE, DEFAULT_QOS)
        self.pub_tf = transport.create_publisher(TF_TOPIC, TF_TYPE, QosProfile("reliable", 100))
        self.pub_tf_static = transport.create_publisher(TF_STATIC_TOPIC, TF_TYPE, LATCHED_QOS)
        self.pub_path = transport.create_publisher(ros.path_topic, PATH_TYPE, DEFAULT_QOS)
        self.pub_fix = transport.create_publisher(ros.fix_topic, NAVSATFIX_TYPE, DEFAULT_QOS)
        self.pub_datum = transport.create_publisher(ros.datum_topic, NAVSATFIX_TYPE, LATCHED_QOS)
        self.pub_diag = transport.create_publisher(DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, DEFAULT_QOS)
        sensor = QosProfile("best_effort", 100)
        self._subs = [
            transport.create_subscription(tp.imu, IMU_TYPE, self.on_imu_raw,
                                          QosProfile("best_effort", max(ros.imu_queue_depth, 1)), raw=True),
            transport.create_subscription(tp.gnss, NAVSATFIX_TYPE, self.on_gnss, sensor),
            transport.create_subscription(tp.frame_angle, JOINT_STATE_TYPE, self.on_frame_angle,
                                          QosProfile("best_effort", 400)),
            transport.create_subscription(tp.points, POINTCLOUD2_TYPE, self.on_points_raw, QosProfile("best_effort", 10),
                                          raw=True),
        ]
        self._services = [transport.create_service("~/reset", TRIGGER, self.on_reset)]
        try:
            self._services.append(transport.create_service("~/set_datum", SET_DATUM, self.on_set_datum))
        except Exception as exc:  # robot_localization's interfaces are not installed: the node runs without it
            transport.log("warn", f"kls_fusion: no ~/set_datum service ({exc})")
        self._publish_tf = bool(ros.publish_tf)
        self._tf_period_ns = int(1e9 / cfg.live.publish_rate_hz) if cfg.live.publish_rate_hz > 0 else 0
        self._decimation = max(cfg.live.path.decimation, 1)
        self._last_tf = -(2**62)
        self._tf_count = 0
        self._path: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=max(cfg.live.path.max_poses, 1))
        self._counts = {tp.imu: 0, tp.gnss: 0, tp.frame_angle: 0, tp.points: 0}
        self._count_t0 = transport.now_ns()
        self._last_fix: tuple[int, int] | None = None  # (status, stamp)
        self._last_error = ""
        self._events: deque[str] = deque(maxlen=50)  # the engine's warnings (time jumps, clock mismatch)
        self._imu_total = 0
        self.published = 0
        self.dropped = {"undecodable": 0, "non_finite": 0, "bad_gnss": 0, "bad_encoder": 0, "no_encoder": 0}
        self.resets = {"service": 0, "clock": 0, "datum": 0}
        self._imu_seconds: deque[float] = deque(maxlen=4000)
        self._odom = F.OdomIntegrator(max_gap_s=max(cfg.live.max_time_jump_s, 0.5))
        self._state = self.engine.state
        self._warned: dict[str, int] = {}
        self._warn_counts: dict[str, int] = {k: 0 for k in WARN_COUNTERS}
        self._last_now: int | None = None
        self._static_l_gnss: np.ndarray | None = None
        self._datum_sent: np.ndarray | None = None
        self._imu_rate_hz = float(cfg.imu.rate_hz or 0.0)
        self._last_imu_t: int | None = None
        self._prev_angle: tuple[int, float] | None = None
        self._prev_rate = 0.0
        self.publish_static()
        period = 1.0 / cfg.live.diagnostics_rate_hz if cfg.live.diagnostics_rate_hz > 0 else 1.0
        self._timers = [transport.create_timer(period, self.publish_diagnostics),
                        transport.create_timer(1.0, self.publish_path)]
        transport.on_set(self.on_parameter)
        self.log_start()

    def _new_engine(self, origin: Any) -> Any:
        from kls_fusion.live.engine import LiveEngine

        return LiveEngine(self.cfg, origin_lla=origin, auto_update=False)

    def log_start(self) -> None:
        cfg, ros, tp = self.cfg, self.cfg.ros, self.cfg.topics
        r = self.t.resolve
        odom = f"{ros.map_frame} -> {ros.odom_frame} -> {ros.base_link_frame}" if ros.odom_frame \
            else f"{ros.map_frame} -> {ros.base_link_frame}"
        self.t.log("info", f"kls_fusion: inputs imu {r(tp.imu)} (queue {ros.imu_queue_depth}), gnss {r(tp.gnss)}, "
                           f"encoder {r(tp.frame_angle)} joint '{tp.frame_joint_name}', points {r(tp.points)}")
        self.t.log("info", f"kls_fusion: outputs odometry {r(ros.odometry_topic)} (child {self._child_frame()}), "
                           f"path {r(ros.path_topic)}, fix {r(ros.fix_topic)}, datum {r(ros.datum_topic)}, "
                           f"tf {'on' if self._publish_tf else 'off'}: {odom} -> {ros.imu_frame}; tf_static "
                           f"{ros.imu_frame} -> {ros.scanner_frame}, {ros.gnss_frame}")
        origin = cfg.frame.origin_lla
        self.t.log("info", f"kls_fusion: lag {cfg.live.lag_s:g} s, keyframes {cfg.live.keyframe_rate_hz:g} Hz, "
                           f"datum {origin if origin else 'first fixed GNSS epoch'}, l_gnss {cfg.extrinsics.l_gnss} "
                           f"m ({'estimated' if cfg.extrinsics.estimate_l_gnss else 'fixed'}), imu delay "
                           f"{cfg.imu.delay_s:g} s")

    def _child_frame(self) -> str:
        ros = self.cfg.ros
        return ros.imu_frame if ros.odometry_child == "imu" else ros.base_link_frame

    def _warn_throttled(self, kind: str, text: str) -> None:
        now = self.t.now_ns()
        last = self._warned.get(kind)
        if last is None or now - last >= WARN_PERIOD_NS or now < last:
            self._warned[kind] = now
            self.t.log("warn", f"kls_fusion: {text}")

    # ------------------------------------------------------------------ inputs

    def _check_clock(self) -> None:
        """The node clock went back (a bag replayed again under use_sim_time): reset the engine."""
        now = self.t.now_ns()
        last = self._last_now
        self._last_now = now
        if last is not None and now < last - CLOCK_BACK_NS:
            self.resets["clock"] += 1
            self.t.log("warn", f"kls_fusion: the node clock jumped back {(last - now) / 1e9:.3f} s (to "
                               f"{now / 1e9:.3f} s; a bag replayed again?): engine reset, aligning again")
            self.reset("clock")

    def on_imu_raw(self, data: bytes | memoryview) -> None:
        self._counts[self.cfg.topics.imu] += 1
        self._imu_total += 1
        try:
            t_ns, gyro, accel = imu_from_cdr(data)
        except (struct.error, ValueError) as exc:
            self.dropped["undecodable"] += 1
            self._last_error = f"{self.cfg.topics.imu}: undecodable Imu message ({exc})"
            self._warn_throttled("imu_decode", f"{self._last_error}; {self.dropped['undecodable']} so far")
            return
        self.on_imu(t_ns, gyro, accel)

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
            self.dropped["non_finite"] += 1
            self._last_error = f"{self.cfg.topics.imu}: non-finite Imu sample at {t_ns} ns dropped"
            self._warn_throttled("imu_nan", f"{self._last_error}; {self.dropped['non_finite']} so far")
            return
        self._check_clock()
        if self._last_imu_t is not None and 0 < t_ns - self._last_imu_t < 100_000_000:
            self._imu_rate_hz = 0.99 * self._imu_rate_hz + 0.01 * 1e9 / (t_ns - self._last_imu_t) \
                if self._imu_rate_hz > 0 else 1e9 / (t_ns - self._last_imu_t)
        self._last_imu_t = t_ns
        a = time.perf_counter()
        pose = self.engine.add_imu(t_ns, gyro, accel)
        self._imu_seconds.append(time.perf_counter() - a)
        self.engine.update()
        if self.engine.events:
            self._take_events()
        if self.engine.state != self._state:
            self._state_changed()
        if pose is not None:
            self.publish_pose(pose)

    def _state_changed(self) -> None:
        old, new = self._state, self.engine.state
        self._state = new
        eng = self.engine
        if new == "tracking" and old in ("waiting", "aligning"):
            h = eng.health()
            self.t.log("info", f"kls_fusion: aligned ({eng.counters.alignments} alignment(s)); heading sigma "
                               f"{h.get('sigma_heading_deg', float('nan')):.2f} deg, datum "
                               f"{np.round(eng.origin_lla, 7).tolist() if eng.origin_lla is not None else '?'}")
        elif new == "dead_reckoning":
            self.t.log("warn", "kls_fusion: dead reckoning: no accepted GNSS fix for "
                               f"{eng.outage_ns() / 1e9:.1f} s")
        else:
            self.t.log("info", f"kls_fusion: state {old} -> {new}"
                               + (f" ({eng.not_aligned_reason()})" if new in ("waiting", "aligning") else ""))

    def reset(self, why: str) -> None:
        """Forget inputs, smoother, odom and path (the map frame is kept)."""
        self.engine.reset()
        self._odom.reset()
        self._path.clear()
        self._last_tf = -(2**62)
        self._last_imu_t = None
        self._state = self.engine.state

    def on_reset(self, request: Any, response: Any) -> Any:
        """~/reset (std_srvs/Trigger)."""
        state = self.engine.state
        self.resets["service"] += 1
        self.reset("service")
        self._last_now = None
        self.t.log("warn", f"kls_fusion: reset by ~/reset (was {state}): aligning again")
        response.success = True
        response.message = f"engine reset (was {state}); waiting for GNSS and aligning again"
        return response

    def on_set_datum(self, request: Any, response: Any) -> Any:
        """~/set_datum (robot_localization/SetDatum): the map origin at the GeoPose's position.

        The map axes stay ENU (a non-identity orientation is ignored with a WARN); the engine
        restarts from the new origin (inputs and smoother forgotten)."""
        pos = request.geo_pose.position
        lla = np.array([float(pos.latitude), float(pos.longitude), float(pos.altitude)])
        if not (np.isfinite(lla).all() and abs(lla[0]) <= 90.0 and abs(lla[1]) <= 180.0):
            self.t.log("error", f"kls_fusion: ~/set_datum refused: {lla.tolist()} is no latitude, longitude, height")
            return response
        o = request.geo_pose.orientation
        q = np.array([float(o.x), float(o.y), float(o.z), float(o.w)])
        if np.linalg.norm(q) > 0 and np.linalg.norm(np.abs(q) - np.array([0.0, 0.0, 0.0, 1.0])) > 1e-6:
            self.t.log("warn", "kls_fusion: ~/set_datum: the orientation is ignored (the map axes are ENU)")
        self.engine = self._new_engine(lla)
        self.resets["datum"] += 1
        self._odom.reset()
        self._path.clear()
        self._state = self.engine.state
        self._datum_sent = None
        self._last_imu_t = None
        self.t.log("warn", f"kls_fusion: datum set to {lla.tolist()} by ~/set_datum: engine restarted, aligning again")
        self.publish_datum()
        return response

    def on_parameter(self, name: str, value: Any) -> str | None:
        """Runtime parameter changes (kls_fusion.io.node_params.RUNTIME_KEYS); a text refuses."""
        if name == "ros.publish_tf":
            self._publish_tf = bool(value)
        elif name == "live.publish_rate_hz":
            if not value >= 0:
                return "live.publish_rate_hz must not be negative"
            self._tf_period_ns = int(1e9 / value) if value > 0 else 0
        elif name == "live.path.decimation":
            if not value > 0:
                return "live.path.decimation must be positive"
            self._decimation = int(value)
        elif name == "live.diagnostics_rate_hz":
            return None  # takes effect at the next start (the timer keeps its period)
        return None

    def on_gnss(self, msg: Any) -> None:
        from msg_adapters.navsatfix import gnss_from_msgs

        self._counts[self.cfg.topics.gnss] += 1
        try:
            fixes = gnss_from_msgs([msg], topic=self.cfg.topics.gnss)
        except Exception as exc:  # a bad message must not stop the node
            self.dropped["bad_gnss"] += 1
            self._last_error = str(exc)
            self._warn_throttled("gnss_bad", f"{exc}; {self.dropped['bad_gnss']} NavSatFix messages dropped so far")
            return
        self._last_fix = (int(fixes.status[0]), int(fixes.t_ns[0]))
        self.engine.add_gnss(fixes)

    def on_frame_angle(self, msg: Any) -> None:
        from msg_adapters.joint_state import frame_angles_from_msgs

        self._counts[self.cfg.topics.frame_angle] += 1
        try:
            angles = frame_angles_from_msgs([msg], self.cfg.topics.frame_joint_name,
                                            topic=self.cfg.topics.frame_angle, allow_missing=True)
        except Exception as exc:
            self.dropped["bad_encoder"] += 1
            self._last_error = str(exc)
            self._warn_throttled("encoder_bad", f"{exc}; {self.dropped['bad_encoder']} JointState messages dropped")
            return
        if len(angles):
            self.engine.add_frame_angles(angles)

    def on_points_raw(self, data: bytes | memoryview) -> None:
        self._counts[self.cfg.topics.points] += 1

    # ------------------------------------------------------------------ outputs

    def _child_state(self, pose: Any) -> tuple[F.ChildState | None, F.ChildState | None, Any]:
        """(base_link state or None without an encoder angle, the Odometry child's state, R_base_imu)."""
        var_w = F.gyro_rate_variance(self.cfg, self._imu_rate_hz)
        cov_v = F.velocity_cov_map(pose)
        base = None
        R_bi = None
        ang = self.engine.frame_angle_at(pose.t_ns)
        if ang is not None:
            prev = self._prev_angle  # the head's rate from the angles at this and the previous pose
            dt = (pose.t_ns - prev[0]) / 1e9 if prev is not None else 0.0
            rate = (ang - prev[1]) / dt if prev is not None and 0.0 < dt < 0.05 else self._prev_rate
            self._prev_angle, self._prev_rate = (pose.t_ns, ang), rate
            _, R_bi = F.base_imu_transform(ang, self.cfg)
            base = F.base_state(pose, R_bi, np.asarray(self.cfg.extrinsics.l_base_imu, dtype=float), rate, var_w,
                                cov_v)
        child = F.imu_state(pose, var_w, cov_v) if self.cfg.ros.odometry_child == "imu" else base
        return base, child, R_bi

    def publish_pose(self, pose: Any) -> None:
        from msg_adapters.builders import odometry_msg, tf_message

        ros = self.cfg.ros
        base, child, R_bi = self._child_state(pose)
        if base is not None and ros.odom_frame:
            self._odom.step(base, R_bi, pose.omega)
        if child is None:
            self.dropped["no_encoder"] += 1
            self._warn_throttled("no_encoder", f"no encoder angle on {self.cfg.topics.frame_angle} at "
                                               f"{pose.t_ns / 1e9:.3f} s: no base_link pose, Odometry not published")
            return
        msg = odometry_msg(child.t_ns, child.p, matrix_to_quat(child.R), frame_id=ros.map_frame,
                           child_frame_id=self._child_frame(), pose_cov=child.pose_cov, v=child.v, w=child.w,
                           twist_cov=child.twist_cov, types=self._types)
        self.pub_odom.publish(msg)
        self.published += 1
        if pose.t_ns - self._last_tf < self._tf_period_ns and pose.t_ns >= self._last_tf:
            return
        self._last_tf = pose.t_ns
        if self._publish_tf and base is not None:
            t = pose.t_ns
            if ros.odom_frame:
                p_mo, R_mo = self._odom.map_to_odom(base)
                transforms = [(t, ros.map_frame, ros.odom_frame, p_mo, matrix_to_quat(R_mo)),
                              (t, ros.odom_frame, ros.base_link_frame, self._odom.p, matrix_to_quat(self._odom.R))]
            else:
                transforms = [(t, ros.map_frame, ros.base_link_frame, base.p, matrix_to_quat(base.R))]
            p_bi = R_bi @ np.asarray(self.cfg.extrinsics.l_base_imu, dtype=float)
            transforms.append((t, ros.base_link_frame, ros.imu_frame, p_bi, matrix_to_quat(R_bi)))
            self.pub_tf.publish(tf_message(transforms, types=self._types))
        self.publish_fix(child)
        self._tf_count += 1
        if self._tf_count % self._decimation == 0:
            self._path.append((child.t_ns, child.p.copy(), matrix_to_quat(child.R)))

    def publish_fix(self, s: F.ChildState) -> None:
        """The fused NavSatFix of the Odometry's child (position covariance ENU, known)."""
        frame = self.engine.frame
        if frame is None:
            return
        lla = frame.enu_to_lla(s.p[None])[0]
        fix = self._last_fix[0] if self._last_fix is not None and self.engine.state == "tracking" else 0
        self.pub_fix.publish(_navsatfix(self._types, s.t_ns, self._child_frame(), lla, s.pose_cov[0:3, 0:3],
                                        max(fix, 0), 3))

    def publish_datum(self) -> None:
        """The map origin, latched (once known, and again when ~/set_datum changes it)."""
        o = self.engine.origin_lla
        if o is None or (self._datum_sent is not None and np.array_equal(o, self._datum_sent)):
            return
        self._datum_sent = o.copy()
        self.pub_datum.publish(_navsatfix(self._types, self.t.now_ns(), self.cfg.ros.map_frame, o, np.zeros((3, 3)),
                                          2, 0))

    def publish_static(self) -> None:
        """imu -> scanner and imu -> gnss on /tf_static (the lever arm as the engine estimates it)."""
        from msg_adapters.builders import tf_message

        l_gnss = np.asarray(self.engine.l_imu_gnss, dtype=float).copy()
        self._static_l_gnss = l_gnss
        now = self.t.now_ns()
        transforms = [(now, a, b, p, q) for a, b, p, q in F.static_transforms(self.cfg, l_gnss=l_gnss)]
        self.pub_tf_static.publish(tf_message(transforms, types=self._types))

    def publish_path(self) -> None:
        from kls_fusion.types import PoseSamples
        from msg_adapters.builders import path_msg

        if not self._path:
            return
        t = np.array([p[0] for p in self._path], dtype=np.int64)
        poses = PoseSamples(t_ns=t, p=np.array([p[1] for p in self._path]), q=np.array([p[2] for p in self._path]),
                            frame=self.cfg.ros.map_frame, child=self._child_frame())
        self.pub_path.publish(path_msg(poses, types=self._types))

    def diagnostics(self) -> list[Any]:
        """The DiagnosticStatus entries (as builders.Diagnostic), levels by meaning (REP-107):

        smoother: OK tracking, and while waiting for the first fix or aligning for up to
        2 x live.alignment.max_s; WARN dead reckoning, aligning longer (the reason in words), no
        usable fix, a time jump that reset the engine since it last tracked, a bad message;
        ERROR GNSS stamps that disagree with the IMU's (the output cannot recover by itself).
        inputs: OK, STALE before the first IMU message, ERROR when the IMU stops.
        """
        from kls_fusion.live.engine import ALIGNING, DEAD_RECKONING, TRACKING, WAITING
        from msg_adapters.builders import Diagnostic

        now = self.t.now_ns()
        dt = max((now - self._count_t0) / 1e9, 1e-3)
        rates = {f"rate {k} Hz": round(v / dt, 2) for k, v in self._counts.items()}
        self._counts = {k: 0 for k in self._counts}
        self._count_t0 = now
        eng = self.engine
        h = eng.health()
        state = h["state"]
        self._take_events()
        gnss_topic = self.cfg.topics.gnss
        fix = "no fix received" if self._last_fix is None else f"NavSatFix status {self._last_fix[0]}"
        reason = eng.not_aligned_reason()
        if state == TRACKING:
            level, text = 0, "tracking"
        elif state == DEAD_RECKONING:
            level, text = 1, f"dead reckoning: {h.get('gnss_age_s', float('nan')):.1f} s since the last accepted GNSS fix"
        elif state == WAITING and eng.counters.gnss == 0:
            level, text = 0, f"waiting for the first GNSS fix on {gnss_topic}"
        else:
            elapsed = h.get("aligning_s", 0.0)
            long = elapsed > 2.0 * self.cfg.live.alignment.max_s
            level = 1 if (long or state == WAITING) else 0
            text = f"{'aligning' if state == ALIGNING else state}: {reason}"
        if eng.gnss_clock_disagrees:
            level = 2
        if eng.time_jumps and state not in (TRACKING, DEAD_RECKONING):
            level = max(level, 1)
        if self._events and state not in (TRACKING, DEAD_RECKONING):
            text += f"; last warning: {self._events[-1]}"
        if self._last_error:
            level = max(level, 1)
        imu_ms = np.array(self._imu_seconds) * 1e3
        values = dict(rates)
        values.update({k: (round(v, 6) if isinstance(v, float) else v) for k, v in h.items()})
        if imu_ms.size:
            values["imu_ms_median"] = round(float(np.median(imu_ms)), 4)
            values["imu_ms_p99"] = round(float(np.percentile(imu_ms, 99)), 4)
        values["odometry_published"] = self.published
        values.update({f"dropped_{k}": v for k, v in self.dropped.items()})
        values.update({f"resets_{k}": v for k, v in self.resets.items()})
        values["dropped_total"] = sum(self.dropped.values()) + eng.counters.imu_late + eng.counters.gnss_late \
            + eng.counters.gnss_clock_mismatch
        values["late_total"] = eng.counters.imu_late + eng.counters.gnss_late
        out = [
            Diagnostic(name="kls_fusion: smoother", level=level, message=f"{text}; {fix}"
                       + (f"; last error: {self._last_error}" if self._last_error else ""),
                       hardware_id="kls_fusion", values=values),
        ]
        imu_topic = self.cfg.topics.imu
        rate_imu = rates[f"rate {imu_topic} Hz"]
        if rate_imu > 0:
            inputs = (0, "ok")
        elif self._imu_total == 0:
            inputs = (3, f"no IMU message received yet on {imu_topic}")
        else:
            inputs = (2, f"IMU silent on {imu_topic} for {dt:.1f} s: no odometry")
        in_values = dict(rates)
        refused = dict(getattr(self.t, "refused", {}) or {})  # samples the transport could not decode
        in_values.update({f"refused {k}": v for k, v in refused.items()})
        if refused and inputs[0] == 0:
            inputs = (1, "refused samples in an encoding other than XCDR1/XCDR2: " +
                      ", ".join(f"{k} {v}" for k, v in sorted(refused.items())))
        out.append(Diagnostic(name="kls_fusion: inputs", level=inputs[0], message=inputs[1], hardware_id="kls_fusion",
                              values=in_values))
        return out

    def _take_events(self) -> None:
        """Move the engine's warnings into the node's log and diagnostics."""
        eng = self.engine
        while eng.events:
            text = eng.events.popleft()
            self._events.append(text)
            self.t.log("warn", f"kls_fusion: {text}")

    def _periodic(self) -> None:
        """Throttled warnings of the engine's drop counters, /tf_static after a lever-arm change, the datum."""
        c = self.engine.counters.__dict__
        for key, what in WARN_COUNTERS.items():
            n = int(c.get(key, 0))
            before = self._warn_counts.get(key, 0)
            if n < before:  # a new engine (set_datum)
                self._warn_counts[key] = n
            elif n > before:
                self._warn_throttled(key, f"{n - before} {what} (engine counter {key}: {n})")
                self._warn_counts[key] = n
        l_now = np.asarray(self.engine.l_imu_gnss, dtype=float)
        if self._static_l_gnss is None or np.max(np.abs(l_now - self._static_l_gnss)) > 1e-3:
            self.publish_static()
        self.publish_datum()

    def publish_diagnostics(self) -> None:
        from msg_adapters.builders import diagnostic_array

        self._periodic()
        self.pub_diag.publish(diagnostic_array(self.t.now_ns(), self.diagnostics(), types=self._types))


def _navsatfix(types: Any, t_ns: int, frame_id: str, lla: np.ndarray, cov_enu: np.ndarray, status: int,
               cov_type: int) -> Any:
    from msg_adapters.common import header_msg
    from msg_adapters.typesys import resolve

    return resolve(types, NAVSATFIX_TYPE)(
        header=header_msg(int(t_ns), frame_id, types),
        status=resolve(types, "sensor_msgs/msg/NavSatStatus")(status=int(status), service=1),
        latitude=float(lla[0]), longitude=float(lla[1]), altitude=float(lla[2]),
        position_covariance=np.asarray(cov_enu, dtype=np.float64).reshape(9).copy(),
        position_covariance_type=int(cov_type))


def run_dds(cfg: Config, *, until: Any = None, config_path: Any = None) -> int:
    """Run the fusion node over plain DDS until SIGINT/SIGTERM (or ``until()``); the params file's
    ``qos_overrides`` (``config_path``) apply to its publishers and subscriptions."""
    import signal

    from kls_fusion.io.node_params import qos_overrides_of
    from kls_fusion.transport.base import setup_logging
    from kls_fusion.transport.dds_transport import DdsTransport

    setup_logging("kls_fusion")
    transport = DdsTransport(node_name="kls_fusion", qos_overrides=qos_overrides_of(config_path))
    node = FusionNode(transport, cfg)
    stop = {"flag": False}

    def _stop(*_: Any) -> None:
        stop["flag"] = True
        transport.shutdown()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        transport.spin(until)
    finally:
        transport.shutdown()
    del node
    return 0


def main(args: list[str] | None = None) -> None:
    """ROS 2 entry point (Jazzy pattern)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from kls_fusion.transport.rclpy_transport import RclpyTransport

    transport = RclpyTransport("kls_fusion", args=args if args is not None else sys.argv)
    try:
        cfg = transport.config(Config())
        FusionNode(transport, cfg)
        rclpy.spin(transport.node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        transport.node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
