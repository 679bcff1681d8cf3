"""The recorder node: the configured topics as serialized messages into one rosbag2 (MCAP) of several files.

Raw subscriptions (no deserialization) -> :class:`kls_fusion.io.bags.SplitBagWriter` at the
receive time of the node clock.  The session folder ``recorder.output_dir/kls_<UTC>/`` is
one rosbag2 (the ``ros2 bag record --max-bag-size`` layout): storage files
``kls_<UTC>_0.mcap``, ``_1.mcap`` ..., the next one opened when the open one exceeds
``recorder.split.size_mb`` or ``recorder.split.duration_s``; ``metadata.yaml`` is rewritten
after each file is closed and lists the closed ones, with the QoS each topic's publishers
offered (as matched, where the transport tells; else the subscription's) -- ``/tf_static``
is subscribed transient local (reliable) and recorded as latched.  ``config.yaml`` beside
them is the configuration in effect.  Every ``recorder.flush_interval_s`` the open file's
pending MCAP chunk is written out and fsync'ed, so a hard kill loses at most that much and
leaves the bag of every closed file readable; ``kls-fusion repair SESSION`` merges the
unfinished file in.  While recording the node holds an ``fcntl.flock`` on
``SESSION/recording.lock`` (:class:`kls_fusion.io.splits.SplitLock`), released and removed
when it stops; ``repair`` refuses a session whose lock is held.  A disk-space guard stops
recording below ``recorder.min_free_space_mb``.  Health (per-topic counts and rates, bytes,
file, free space) goes to /diagnostics.  ``recorder.process_on_stop`` starts ``kls-fusion
process`` on the bag when it stops.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from kls_fusion.config import Config, dump_config
from kls_fusion.errors import ConfigError
from kls_fusion.io.splits import SplitLock
from kls_fusion.transport.base import DEFAULT_QOS, LATCHED_QOS, QosProfile, Transport

KNOWN_TYPES = {
    "/kls/odometry": "nav_msgs/msg/Odometry",
    "/kls/path": "nav_msgs/msg/Path",
    "/kls/fix": "sensor_msgs/msg/NavSatFix",
    "/kls/datum": "sensor_msgs/msg/NavSatFix",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}


def recorded_topics(cfg: Config) -> dict[str, str]:
    """topic -> msgtype of what the recorder records (recorder.topics or the four inputs)."""
    tp = cfg.topics
    known = {
        tp.imu: "sensor_msgs/msg/Imu",
        tp.gnss: "sensor_msgs/msg/NavSatFix",
        tp.frame_angle: "sensor_msgs/msg/JointState",
        tp.points: "sensor_msgs/msg/PointCloud2",
        **KNOWN_TYPES,
    }
    if not cfg.recorder.topics:
        return {t: known[t] for t in (tp.imu, tp.gnss, tp.frame_angle, tp.points)}
    out = {}
    for i, entry in enumerate(cfg.recorder.topics):
        name, _, msgtype = entry.partition(":")
        msgtype = msgtype or known.get(name, "")
        if not msgtype or msgtype.count("/") != 2:
            raise ConfigError(
                f"config key 'recorder.topics[{i}]': {entry!r} has no known message type; "
                "write it as 'topic:pkg/msg/Type'"
            )
        out[name] = msgtype
    return out


def flush_bag(writer: Any) -> bool:
    """Write out the pending MCAP chunk of an open BagWriter / SplitBagWriter and fsync; False if not possible.

    Reaches through :class:`kls_fusion.io.bags.BagWriter` to rosbags' MCAP storage
    (``Writer.storage.close_chunk()`` and its file); without them only whole files are safe.
    """
    storage = getattr(getattr(writer, "_writer", None), "storage", None)
    chunk = getattr(storage, "chunk", None)
    bio = getattr(storage, "bio", None)
    if storage is None or chunk is None or bio is None or not hasattr(storage, "close_chunk"):
        return False
    if chunk.bio.tell() > 0 and chunk.msgs:
        storage.close_chunk()
    bio.flush()
    os.fsync(bio.fileno())
    return True


class RecorderNode:
    """The node logic; see the module docstring."""

    def __init__(self, transport: Transport, cfg: Config, out_dir: str | Path | None = None,
                 config_path: str | Path | None = None) -> None:
        from kls_fusion.io.bags import SplitBagWriter

        self.t = transport
        self.cfg = cfg
        rc = cfg.recorder
        self.topics = recorded_topics(cfg)
        root = Path(out_dir if out_dir is not None else rc.output_dir)
        root.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d_%H%M%S", time.gmtime())
        self.session = root / f"kls_{stamp}"
        n = 1
        while self.session.exists():
            self.session = root / f"kls_{stamp}_{n}"
            n += 1
        self.session.mkdir()
        dump_config(cfg, self.session / "config.yaml")
        self.config_path = Path(config_path) if config_path else self.session / "config.yaml"
        self.bag = SplitBagWriter(self.session).open()
        self._lock: SplitLock | None = SplitLock(self.session).acquire()
        self._file_t0 = transport.now_ns()
        self._file_bytes = 0
        self.bytes_total = 0
        self.counts = {t: 0 for t in self.topics}
        self._rate_counts = dict(self.counts)
        self._rate_t0 = transport.now_ns()
        self.recording = True
        self.stopped_reason = ""
        self.flushable = True
        self._last_error = ""
        self._offered_known: set[str] = set()
        qos = QosProfile("reliable", 1000) if rc.reliable else QosProfile("best_effort", 1000)
        self._qos = {topic: (LATCHED_QOS if topic == "/tf_static" else qos) for topic in self.topics}
        from kls_fusion.io.bags import qos_profile

        for topic, msgtype in self.topics.items():
            q = self._qos[topic]
            self.bag.add_topic(topic, msgtype, qos=[qos_profile(q.reliability == "reliable", q.depth,
                                                                q.durability == "transient_local")])
        self._subs = [
            transport.create_subscription(topic, msgtype, self._callback(topic), self._qos[topic], raw=True)
            for topic, msgtype in self.topics.items()
        ]
        self.pub_diag = transport.create_publisher("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", DEFAULT_QOS)
        self._timers = [
            transport.create_timer(max(rc.flush_interval_s, 0.05), self.flush),
            transport.create_timer(1.0, self.publish_diagnostics),
        ]
        transport.log("info", f"kls_recorder: recording {', '.join(self.topics)} to {self.session} (files of "
                              f"{rc.split.size_mb:g} MB / {rc.split.duration_s:g} s)")

    @property
    def files(self) -> list[Path]:
        """The bag's storage files so far (closed ones, then the open one)."""
        out = [self.session / f["path"] for f in self.bag.files]
        if self.bag.current is not None and self.bag._writer is not None:
            out.append(self.bag.current)
        return out

    @property
    def splits(self) -> list[Path]:
        """The recorded bag (one: the session folder), as a list for callers of earlier versions."""
        return [self.session]

    # ------------------------------------------------------------------ files

    def _offered(self, topic: str) -> None:
        """Record the QoS the topic's publishers offer (once per topic, where the transport tells)."""
        self._offered_known.add(topic)
        profiles = self.t.offered_qos(topic)
        if profiles:
            from kls_fusion.io.bags import qos_profile

            msgtype = self.topics[topic]
            self.bag.add_topic(topic, msgtype, qos=[qos_profile(q.reliability == "reliable", q.depth,
                                                                q.durability == "transient_local") for q in profiles])

    def _close_file(self) -> None:
        self.bag.split()
        self._file_t0 = self.t.now_ns()
        self._file_bytes = 0

    def _callback(self, topic: str) -> Any:
        def on_message(data: bytes | memoryview) -> None:
            if not self.recording:
                return
            if topic not in self._offered_known:
                self._offered(topic)
            now = self.t.now_ns()
            try:
                self.bag.write_raw(topic, now, data)
            except Exception as exc:  # keep recording the other topics
                self._last_error = f"{topic}: {exc}"
                return
            size = len(data)
            self.counts[topic] += 1
            self._rate_counts[topic] += 1
            self._file_bytes += size
            self.bytes_total += size
            rc = self.cfg.recorder
            if self._file_bytes > rc.split.size_mb * 1e6 or now - self._file_t0 > rc.split.duration_s * 1e9:
                self._close_file()

        return on_message

    def flush(self) -> None:
        """Flush the open split; check the free disk space."""
        if self.bag._writer is not None and self.flushable:
            self.flushable = flush_bag(self.bag)
        free_mb = shutil.disk_usage(self.session).free / 1e6
        if self.recording and free_mb < self.cfg.recorder.min_free_space_mb:
            self.recording = False
            self.stopped_reason = f"free disk space {free_mb:.0f} MB below recorder.min_free_space_mb"
            self._finish()
            self.t.log("error", f"recorder stopped: {self.stopped_reason}")

    def _finish(self) -> None:
        """Close the bag (metadata.yaml final) and release the lock (idempotent)."""
        if self._lock is None:
            return
        try:
            self.bag.close()
        finally:
            self._lock.release()
            self._lock = None

    def stop(self) -> list[Path]:
        """Close the bag (clean shutdown) and start processing if configured; returns [the bag]."""
        self.recording = False
        self._finish()
        if self.cfg.recorder.process_on_stop:
            self.start_processing()
        return self.splits

    def start_processing(self) -> subprocess.Popen[bytes] | None:
        """Start ``kls-fusion process`` on the bag, detached from this process."""
        if not (self.session / "metadata.yaml").exists():
            return None
        out = self.session.with_name(self.session.name + "_processed")
        cmd = [sys.executable, "-m", "kls_fusion", "process", str(self.session), "--config", str(self.config_path),
               "--out", str(out)]
        log = open(self.session.with_name(self.session.name + "_process.log"), "ab")
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    # ------------------------------------------------------------------ health

    def diagnostics(self) -> list[Any]:
        from msg_adapters.builders import Diagnostic

        now = self.t.now_ns()
        dt = max((now - self._rate_t0) / 1e9, 1e-3)
        values: dict[str, Any] = {f"rate {k} Hz": round(v / dt, 2) for k, v in self._rate_counts.items()}
        values.update({f"count {k}": v for k, v in self.counts.items()})
        self._rate_counts = {k: 0 for k in self._rate_counts}
        self._rate_t0 = now
        free_mb = shutil.disk_usage(self.session).free / 1e6
        files = self.files
        values.update({"bytes": self.bytes_total, "bag": str(self.session), "file": str(files[-1]) if files else "",
                       "files": len(files), "free_mb": round(free_mb, 1), "flushing": self.flushable})
        if not self.recording:
            level, msg = 2, f"not recording: {self.stopped_reason or 'stopped'}"
        elif self._last_error:
            level, msg = 1, self._last_error
        else:
            level, msg = 0, f"recording to {self.session}"
        return [Diagnostic(name="kls_fusion: recorder", level=level, message=msg, hardware_id="kls_recorder",
                           values=values)]

    def publish_diagnostics(self) -> None:
        from msg_adapters.builders import diagnostic_array

        self.pub_diag.publish(diagnostic_array(self.t.now_ns(), self.diagnostics(), types=self.t.types))


def run_dds(cfg: Config, *, out_dir: str | Path | None = None, config_path: str | Path | None = None,
            until: Any = None) -> int:
    """Run the recorder over plain DDS until SIGINT/SIGTERM; closes the split cleanly."""
    import signal

    from kls_fusion.io.node_params import qos_overrides_of
    from kls_fusion.transport.base import setup_logging
    from kls_fusion.transport.dds_transport import DdsTransport

    setup_logging("kls_recorder")
    transport = DdsTransport(node_name="kls_recorder", qos_overrides=qos_overrides_of(config_path))
    node = RecorderNode(transport, cfg, out_dir=out_dir, config_path=config_path)

    def _stop(*_: Any) -> None:
        transport.shutdown()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    print(f"recording to {node.session}", flush=True)
    try:
        transport.spin(until)
    finally:
        node.stop()
        transport.shutdown()
    return 0


def main(args: list[str] | None = None) -> None:
    """ROS 2 entry point (Jazzy pattern)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from kls_fusion.transport.rclpy_transport import RclpyTransport

    transport = RclpyTransport("kls_recorder", args=args if args is not None else sys.argv)
    node = None
    try:
        cfg = transport.config(Config())
        node = RecorderNode(transport, cfg)
        rclpy.spin(transport.node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.stop()
        transport.node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":  # pragma: no cover
    main()
