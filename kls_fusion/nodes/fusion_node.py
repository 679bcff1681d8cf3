"""The live fusion node: sensor topics in, /kls/odometry, /tf, /kls/path, /diagnostics out.

Thin logic against :class:`~kls_fusion.transport.base.Transport`: converts messages at the
edge (msg_adapters), calls :class:`~kls_fusion.live.engine.LiveEngine`, publishes.

* subscribes ``topics.imu`` (raw CDR, decoded here without deserialization), ``topics.gnss``,
  ``topics.frame_angle`` (JointState, joint ``topics.frame_joint_name``) and
  ``topics.points`` (counted for the diagnostics only; the live engine uses no LiDAR);
* publishes per IMU sample ``nav_msgs/Odometry`` (frame ``map``, child ``imu``, pose
  covariance in ROS order, twist in the imu frame); ``/tf`` map->imu and map->base_link
  (from the encoder angle) at ``live.publish_rate_hz`` (0 = per sample); ``/kls/path``
  every ``live.path.decimation``-th tf pose (at most ``live.path.max_poses``) once a second;
  ``/diagnostics`` at ``live.diagnostics_rate_hz`` (input rates, fix status, smoother health,
  why it is not aligned; levels by meaning, see :meth:`FusionNode.diagnostics`); the
  engine's warnings (time jumps, clock disagreement) are logged as they happen.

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
from kls_fusion.transport.base import DEFAULT_QOS, SENSOR_QOS, Transport

IMU_TYPE = "sensor_msgs/msg/Imu"
NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
ODOMETRY_TOPIC = "/kls/odometry"
PATH_TOPIC = "/kls/path"
TF_TOPIC = "/tf"
DIAGNOSTICS_TOPIC = "/diagnostics"


def imu_from_cdr(data: bytes | memoryview) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp ns, gyro (3,), accel (3,)) of one serialized sensor_msgs/Imu (XCDR1, either endian).

    Layout after the 4-byte encapsulation header: int32 sec, uint32 nanosec, string
    frame_id (uint32 length incl. NUL, bytes), padding to 8, then 37 float64: orientation
    (4), its covariance (9), angular_velocity (3), covariance (9), linear_acceleration (3),
    covariance (9).
    """
    buf = memoryview(data)
    little = buf[1] == 1
    end = "<" if little else ">"
    sec, nsec, n = struct.unpack_from(end + "iII", buf, 4)
    pos = 12 + 4 + n - 4  # payload offset of the end of frame_id (header = 4 bytes)
    pos = 4 + ((pos + 7) & ~7)
    d = np.frombuffer(buf, dtype=np.dtype(end + "f8"), count=37, offset=pos)
    return sec * 1_000_000_000 + nsec, d[13:16].astype(float), d[25:28].astype(float)


class FusionNode:
    """The node logic; ``transport`` provides pub/sub, clock and timers."""

    def __init__(self, transport: Transport, cfg: Config) -> None:
        from kls_fusion.live.engine import LiveEngine

        self.t = transport
        self.cfg = cfg
        self.engine = LiveEngine(cfg, auto_update=False)
        tp = cfg.topics
        live = cfg.live
        self._types = transport.types
        self.pub_odom = transport.create_publisher(ODOMETRY_TOPIC, ODOMETRY_TYPE, DEFAULT_QOS)
        self.pub_tf = transport.create_publisher(TF_TOPIC, TF_TYPE, DEFAULT_QOS)
        self.pub_path = transport.create_publisher(PATH_TOPIC, PATH_TYPE, DEFAULT_QOS)
        self.pub_diag = transport.create_publisher(DIAGNOSTICS_TOPIC, DIAGNOSTICS_TYPE, DEFAULT_QOS)
        self._subs = [
            transport.create_subscription(tp.imu, IMU_TYPE, self.on_imu_raw, SENSOR_QOS, raw=True),
            transport.create_subscription(tp.gnss, NAVSATFIX_TYPE, self.on_gnss, SENSOR_QOS),
            transport.create_subscription(tp.frame_angle, JOINT_STATE_TYPE, self.on_frame_angle, SENSOR_QOS),
            transport.create_subscription(tp.points, POINTCLOUD2_TYPE, self.on_points_raw, SENSOR_QOS, raw=True),
        ]
        self._tf_period_ns = int(1e9 / live.publish_rate_hz) if live.publish_rate_hz > 0 else 0
        self._last_tf = -(2**62)
        self._tf_count = 0
        self._path: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=max(live.path.max_poses, 1))
        self._counts = {tp.imu: 0, tp.gnss: 0, tp.frame_angle: 0, tp.points: 0}
        self._count_t0 = transport.now_ns()
        self._last_fix: tuple[int, int] | None = None  # (status, stamp)
        self._last_error = ""
        self._events: deque[str] = deque(maxlen=50)  # the engine's warnings (time jumps, clock mismatch)
        self._imu_total = 0
        self.published = 0
        self._imu_seconds: deque[float] = deque(maxlen=4000)
        period = 1.0 / live.diagnostics_rate_hz if live.diagnostics_rate_hz > 0 else 1.0
        self._timers = [transport.create_timer(period, self.publish_diagnostics),
                        transport.create_timer(1.0, self.publish_path)]

    # ------------------------------------------------------------------ inputs

    def on_imu_raw(self, data: bytes | memoryview) -> None:
        self._counts[self.cfg.topics.imu] += 1
        self._imu_total += 1
        try:
            t_ns, gyro, accel = imu_from_cdr(data)
        except (struct.error, ValueError) as exc:
            self._last_error = f"{self.cfg.topics.imu}: undecodable Imu message ({exc})"
            return
        self.on_imu(t_ns, gyro, accel)

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
            self._last_error = f"{self.cfg.topics.imu}: non-finite Imu sample at {t_ns} ns dropped"
            return
        a = time.perf_counter()
        pose = self.engine.add_imu(t_ns, gyro, accel)
        self._imu_seconds.append(time.perf_counter() - a)
        self.engine.update()
        if self.engine.events:
            self._take_events()
        if pose is not None:
            self.publish_pose(pose)

    def on_gnss(self, msg: Any) -> None:
        from msg_adapters.navsatfix import gnss_from_msgs

        self._counts[self.cfg.topics.gnss] += 1
        try:
            fixes = gnss_from_msgs([msg], topic=self.cfg.topics.gnss)
        except Exception as exc:  # a bad message must not stop the node
            self._last_error = str(exc)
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
            self._last_error = str(exc)
            return
        if len(angles):
            self.engine.add_frame_angles(angles)

    def on_points_raw(self, data: bytes | memoryview) -> None:
        self._counts[self.cfg.topics.points] += 1

    # ------------------------------------------------------------------ outputs

    def publish_pose(self, pose: Any) -> None:
        from msg_adapters.builders import odometry_msg, tf_message

        R = pose.R_map_imu
        msg = odometry_msg(pose.t_ns, pose.p, pose.q, frame_id="map", child_frame_id="imu",
                           pose_cov=pose.cov, v=R.T @ pose.v, w=pose.omega, types=self._types)
        self.pub_odom.publish(msg)
        self.published += 1
        if pose.t_ns - self._last_tf >= self._tf_period_ns:
            self._last_tf = pose.t_ns
            transforms = [(pose.t_ns, "map", "imu", pose.p, pose.q)]
            base = self.engine.base_pose(pose)
            if base is not None:
                from kls_fusion.geometry.so3 import matrix_to_quat

                transforms.append((pose.t_ns, "map", "base_link", base[0], matrix_to_quat(base[1])))
            self.pub_tf.publish(tf_message(transforms, types=self._types))
            self._tf_count += 1
            if self._tf_count % max(self.cfg.live.path.decimation, 1) == 0:
                self._path.append((pose.t_ns, pose.p.copy(), pose.q.copy()))

    def publish_path(self) -> None:
        from kls_fusion.types import PoseSamples
        from msg_adapters.builders import path_msg

        if not self._path:
            return
        t = np.array([p[0] for p in self._path], dtype=np.int64)
        poses = PoseSamples(t_ns=t, p=np.array([p[1] for p in self._path]), q=np.array([p[2] for p in self._path]))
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
        out.append(Diagnostic(name="kls_fusion: inputs", level=inputs[0], message=inputs[1], hardware_id="kls_fusion",
                              values=rates))
        return out

    def _take_events(self) -> None:
        """Move the engine's warnings into the node's log and diagnostics."""
        eng = self.engine
        while eng.events:
            text = eng.events.popleft()
            self._events.append(text)
            self.t.log("warn", f"kls_fusion: {text}")

    def publish_diagnostics(self) -> None:
        from msg_adapters.builders import diagnostic_array

        self.pub_diag.publish(diagnostic_array(self.t.now_ns(), self.diagnostics(), types=self._types))


def run_dds(cfg: Config, *, until: Any = None) -> int:
    """Run the fusion node over plain DDS until SIGINT/SIGTERM (or ``until()``)."""
    import signal

    from kls_fusion.transport.dds_transport import DdsTransport

    transport = DdsTransport()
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
