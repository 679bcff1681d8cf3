"""The recorder node: the configured topics as serialized messages into rosbag2 MCAP splits.

Raw subscriptions (no deserialization) -> :meth:`kls_fusion.io.bags.BagWriter.write_raw`
at the receive time of the node clock.  A session folder ``recorder.output_dir/kls_<UTC>/``
holds one complete rosbag2 per split (``split_0000`` ...); a split is closed (metadata.yaml
written) and the next one opened when it exceeds ``recorder.split.size_mb`` or
``recorder.split.duration_s``.  Every ``recorder.flush_interval_s`` the open split's
pending MCAP chunk is written out and fsync'ed, so a hard kill loses at most that much
and leaves every earlier split readable; ``kls-fusion repair SPLIT`` makes the unfinished
one readable.  While a split is open the node holds an ``fcntl.flock`` on
``SPLIT/recording.lock`` (:class:`kls_fusion.io.splits.SplitLock`), released and removed
when the split is closed; ``repair`` refuses a split whose lock is held.  A disk-space guard stops recording below ``recorder.min_free_space_mb``.
Health (per-topic counts and rates, bytes, split, free space) goes to /diagnostics.
``recorder.process_on_stop`` starts ``kls-fusion process`` on the splits when it stops.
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
from kls_fusion.transport.base import DEFAULT_QOS, SENSOR_QOS, QosProfile, Transport

KNOWN_TYPES = {
    "/kls/odometry": "nav_msgs/msg/Odometry",
    "/kls/path": "nav_msgs/msg/Path",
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
    """Write out the pending MCAP chunk of an open BagWriter and fsync; False if not possible.

    Reaches through :class:`kls_fusion.io.bags.BagWriter` to rosbags' MCAP storage
    (``Writer.storage.close_chunk()`` and its file); without them only whole splits are safe.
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
        from kls_fusion.io.bags import BagWriter

        self.t = transport
        self.cfg = cfg
        rc = cfg.recorder
        self._BagWriter = BagWriter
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
        self.splits: list[Path] = []
        self._writer: Any = None
        self._lock: SplitLock | None = None
        self._split_t0 = 0
        self._split_bytes = 0
        self.bytes_total = 0
        self.counts = {t: 0 for t in self.topics}
        self._rate_counts = dict(self.counts)
        self._rate_t0 = transport.now_ns()
        self.recording = True
        self.stopped_reason = ""
        self.flushable = True
        self._last_error = ""
        qos = QosProfile("reliable", 1000) if rc.reliable else QosProfile("best_effort", 1000)
        self._subs = [
            transport.create_subscription(topic, msgtype, self._callback(topic), qos, raw=True)
            for topic, msgtype in self.topics.items()
        ]
        self.pub_diag = transport.create_publisher("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", DEFAULT_QOS)
        self._open_split()
        self._timers = [
            transport.create_timer(max(rc.flush_interval_s, 0.05), self.flush),
            transport.create_timer(1.0, self.publish_diagnostics),
        ]
        _ = SENSOR_QOS

    # ------------------------------------------------------------------ splits

    def _open_split(self) -> None:
        path = self.session / f"split_{len(self.splits):04d}"
        writer = self._BagWriter(path)
        writer.open()
        self._lock = SplitLock(path).acquire()
        for topic, msgtype in self.topics.items():
            writer.add_topic(topic, msgtype)
        self._writer = writer
        self.splits.append(path)
        self._split_t0 = self.t.now_ns()
        self._split_bytes = 0

    def _close_split(self) -> None:
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.close()
            finally:
                if self._lock is not None:
                    self._lock.release()
                    self._lock = None

    def _callback(self, topic: str) -> Any:
        def on_message(data: bytes | memoryview) -> None:
            if not self.recording or self._writer is None:
                return
            now = self.t.now_ns()
            try:
                self._writer.write_raw(topic, now, data)
            except Exception as exc:  # keep recording the other topics
                self._last_error = f"{topic}: {exc}"
                return
            size = len(data)
            self.counts[topic] += 1
            self._rate_counts[topic] += 1
            self._split_bytes += size
            self.bytes_total += size
            rc = self.cfg.recorder
            if self._split_bytes > rc.split.size_mb * 1e6 or now - self._split_t0 > rc.split.duration_s * 1e9:
                self._close_split()
                self._open_split()

        return on_message

    def flush(self) -> None:
        """Flush the open split; check the free disk space."""
        if self._writer is not None and self.flushable:
            self.flushable = flush_bag(self._writer)
        free_mb = shutil.disk_usage(self.session).free / 1e6
        if self.recording and free_mb < self.cfg.recorder.min_free_space_mb:
            self.recording = False
            self.stopped_reason = f"free disk space {free_mb:.0f} MB below recorder.min_free_space_mb"
            self._close_split()
            self.t.log("error", f"recorder stopped: {self.stopped_reason}")

    def stop(self) -> list[Path]:
        """Close the open split (clean shutdown) and start processing if configured."""
        self.recording = False
        self._close_split()
        if self.cfg.recorder.process_on_stop:
            self.start_processing()
        return self.splits

    def start_processing(self) -> subprocess.Popen[bytes] | None:
        """Start ``kls-fusion process`` on every non-empty split, detached from this process."""
        cmds = []
        for i, split in enumerate(self.splits):
            if not (split / "metadata.yaml").exists():
                continue
            out = self.session / f"processed_{i:04d}"
            cmds.append([sys.executable, "-m", "kls_fusion", "process", str(split), "--config",
                         str(self.config_path), "--out", str(out)])
        if not cmds:
            return None
        script = " ; ".join(" ".join(f"'{a}'" for a in c) for c in cmds)
        log = open(self.session / "process.log", "ab")
        return subprocess.Popen(["sh", "-c", script], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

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
        values.update({"bytes": self.bytes_total, "split": str(self.splits[-1]) if self.splits else "",
                       "splits": len(self.splits), "free_mb": round(free_mb, 1), "flushing": self.flushable})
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

    from kls_fusion.transport.dds_transport import DdsTransport

    transport = DdsTransport()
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
