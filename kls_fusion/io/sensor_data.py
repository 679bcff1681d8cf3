"""Sensor data of a bag as containers: IMU, GNSS, encoder angles in one pass; scans streamed.

Stamps are the header stamps (sensor time), never the bag's log time.  Containers keep
the bag's message order (log time); sorting and de-duplication are the job of
``estimation.preprocess``.  Conversion runs in chunks straight from the serialized bytes
(:mod:`msg_adapters.raw`), so an hour at 400 Hz loads in seconds with bounded memory.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import BagError, MessageError
from kls_fusion.io.bags import BagReader
from msg_adapters.containers import FrameAngles, GnssFixes, ImuSamples, Scan

IMU_TYPE = "sensor_msgs/msg/Imu"
NAVSATFIX_TYPE = "sensor_msgs/msg/NavSatFix"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
CHUNK = 20000  # messages per conversion chunk
CLOCK_TOLERANCE_NS = 1_000_000_000  # header-minus-log offsets may differ by this much between topics


@dataclass
class SensorData:
    """IMU, GNSS and encoder data of a bag.

    imu: ImuSamples (header stamps, bag order); gnss: GnssFixes; frame_angles: FrameAngles,
    or None when the bag has no encoder topic (an IMU that does not rotate); warnings:
    human-readable notes for the caller to log (clock problems, no-fix epochs, ...).
    """

    imu: ImuSamples
    gnss: GnssFixes
    frame_angles: FrameAngles | None
    warnings: list[str] = field(default_factory=list)


class _Opened:
    """Use an open BagReader as is, or open (and later close) a path."""

    def __init__(self, bag: str | Path | BagReader) -> None:
        self.own = not isinstance(bag, BagReader)
        self.reader = BagReader(bag) if self.own else bag  # type: ignore[arg-type]

    def __enter__(self) -> BagReader:
        return self.reader.open() if self.own else self.reader

    def __exit__(self, *exc: Any) -> None:
        if self.own:
            self.reader.close()


def _stamp_checks(topic: str, t_ns: np.ndarray) -> list[str]:
    out = []
    if t_ns.size > 1:
        dt = np.diff(t_ns)
        back, dup = int(np.count_nonzero(dt < 0)), int(np.count_nonzero(dt == 0))
        if back:
            out.append(f"{topic}: {back} header stamps go backwards (non-monotonic sensor clock or reordering)")
        if dup:
            out.append(f"{topic}: {dup} duplicate header stamps")
    return out


def clock_offset_warnings(offsets_ns: dict[str, float]) -> list[str]:
    """Warn when the median (header stamp - log time) differs between topics by more than 1 s."""
    if len(offsets_ns) < 2:
        return []
    lo = min(offsets_ns, key=lambda k: offsets_ns[k])
    hi = max(offsets_ns, key=lambda k: offsets_ns[k])
    if offsets_ns[hi] - offsets_ns[lo] <= CLOCK_TOLERANCE_NS:
        return []
    listing = ", ".join(f"{k} {v * 1e-9:+.3f} s" for k, v in sorted(offsets_ns.items()))
    return [
        f"sensor clocks disagree: header stamp minus log time differs by "
        f"{(offsets_ns[hi] - offsets_ns[lo]) * 1e-9:.3f} s between {lo} and {hi} ({listing})"
    ]


def load_sensor_data(
    bag: str | Path | BagReader,
    cfg: Config,
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> SensorData:
    """Read the IMU, GNSS and encoder topics of ``cfg.topics`` from ``bag`` in one pass.

    ``start_ns``/``end_ns`` filter on log time.  Missing IMU or GNSS topic (or one of
    another type, or without messages) -> BagError naming the topic and listing the bag's
    topics; a missing encoder topic gives ``frame_angles=None`` and a warning.  Bad
    messages -> MessageError naming topic, index and stamp.
    """
    from msg_adapters.navsatfix import gnss_from_msgs
    from msg_adapters.raw import frame_angles_from_raw, imu_from_raw

    tp = cfg.topics
    with _Opened(bag) as reader:
        warnings: list[str] = []
        for topic, msgtype in ((tp.imu, IMU_TYPE), (tp.gnss, NAVSATFIX_TYPE)):
            info = reader.require(topic, msgtype)
            if info.count == 0:
                raise BagError(f"bag {reader.path}: topic {topic} has no messages")
        topics = [tp.imu, tp.gnss]
        has_frame = tp.frame_angle in reader.topics and reader.topics[tp.frame_angle].count > 0
        if has_frame:
            reader.require(tp.frame_angle, JOINT_STATE_TYPE)
            topics.append(tp.frame_angle)
        else:
            warnings.append(
                f"no encoder topic {tp.frame_angle} in the bag: treating the IMU as not rotating "
                "(no head-angle constraints)"
            )
        fmt = reader.format
        raw: dict[str, list[bytes]] = {t: [] for t in topics}
        logs: dict[str, list[int]] = {t: [] for t in topics}
        parts: dict[str, list[Any]] = {t: [] for t in topics}
        log_parts: dict[str, list[np.ndarray]] = {t: [] for t in topics}
        done = dict.fromkeys(topics, 0)
        msgtypes: dict[str, str] = {}

        def flush(topic: str) -> None:
            chunk = raw[topic]
            if not chunk:
                return
            first = done[topic]
            if topic == tp.imu:
                part: Any = imu_from_raw(chunk, fmt=fmt, topic=topic, first_index=first)
            elif topic == tp.gnss:
                msgs = [reader.deserialize(r, msgtypes[topic], topic=topic) for r in chunk]
                part = gnss_from_msgs(msgs, topic=topic, first_index=first)
            else:
                part = frame_angles_from_raw(
                    chunk, tp.frame_joint_name, fmt=fmt, topic=topic, first_index=first, allow_missing=True
                )
            parts[topic].append(part)
            log_parts[topic].append(np.asarray(logs[topic], dtype=np.int64))
            done[topic] += len(chunk)
            raw[topic] = []
            logs[topic] = []

        for topic, _log_ns, data, msgtype in reader.raw_messages(topics, start_ns, end_ns):
            msgtypes[topic] = msgtype
            raw[topic].append(data)
            logs[topic].append(_log_ns)
            if len(raw[topic]) >= CHUNK:
                flush(topic)
        for topic in topics:
            flush(topic)

        def joined(topic: str, cls: Any) -> Any:
            if not parts[topic]:
                raise BagError(
                    f"bag {reader.path}: topic {topic} has no messages"
                    + ("" if start_ns is None and end_ns is None else " in the requested time range")
                )
            return cls.concat(parts[topic])

        imu = joined(tp.imu, ImuSamples)
        gnss = joined(tp.gnss, GnssFixes)
        frame_angles: FrameAngles | None = None
        if has_frame and parts[tp.frame_angle]:
            frame_angles = FrameAngles.concat(parts[tp.frame_angle])
            skipped = done[tp.frame_angle] - len(frame_angles)
            if len(frame_angles) == 0:
                raise MessageError(
                    f"topic {tp.frame_angle}: no JointState message names joint {tp.frame_joint_name!r}; "
                    "set topics.frame_joint_name"
                )
            if skipped:
                warnings.append(
                    f"{tp.frame_angle}: {skipped} JointState messages without joint {tp.frame_joint_name!r} skipped"
                )

    offsets: dict[str, float] = {}
    for topic, stamps in ((tp.imu, imu.t_ns), (tp.gnss, gnss.t_ns)) + (
        ((tp.frame_angle, frame_angles.t_ns),) if frame_angles is not None else ()
    ):
        warnings += _stamp_checks(topic, stamps)
        log = np.concatenate(log_parts[topic]) if log_parts[topic] else np.zeros(0, np.int64)
        if topic == tp.frame_angle and len(log) != len(stamps):
            continue  # skipped messages: rows no longer pair up
        offsets[topic] = float(np.median(stamps - log))
    warnings += clock_offset_warnings(offsets)
    no_fix = int(np.count_nonzero(gnss.status < 0))
    if no_fix:
        warnings.append(f"{tp.gnss}: {no_fix} of {len(gnss)} epochs without a fix (status < 0)")
    return SensorData(imu=imu, gnss=gnss, frame_angles=frame_angles, warnings=warnings)


class ScanIterator:
    """Iterator over the clouds of ``cfg.topics.points``: one :class:`Scan` per message.

    Streams (one message in memory at a time).  While/after iterating: ``n_messages``,
    ``n_points`` (kept), ``n_dropped`` (non-finite points removed), ``time_source`` (the
    resolved convention) and ``warnings`` (e.g. clouds without a per-point time field: the
    caller should tell the user that every point gets its message's header stamp).
    The bag is opened on the first ``next()``; a missing topic raises BagError then.
    """

    def __init__(
        self,
        bag: str | Path | BagReader,
        cfg: Config,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> None:
        self.bag = bag
        self.cfg = cfg
        self.start_ns = start_ns
        self.end_ns = end_ns
        self.n_messages = 0
        self.n_points = 0
        self.n_dropped = 0
        self.time_source = ""
        self.warnings: list[str] = []
        self._gen: Iterator[Scan] | None = None

    def __iter__(self) -> ScanIterator:
        return self

    def __next__(self) -> Scan:
        if self._gen is None:
            self._gen = self._scans()
        return next(self._gen)

    def close(self) -> None:
        """Stop early and close the bag (if this iterator opened it)."""
        if self._gen is not None:
            self._gen.close()  # type: ignore[attr-defined]

    def _scans(self) -> Iterator[Scan]:
        from msg_adapters.pointcloud2 import decode_cloud

        topic = self.cfg.topics.points
        convention = self.cfg.lidar.time_convention
        time_field = self.cfg.lidar.time_field
        with _Opened(self.bag) as reader:
            reader.require(topic, POINTCLOUD2_TYPE)
            for index, (_, t_log, msg) in enumerate(reader.messages(topic, self.start_ns, self.end_ns)):
                dec = decode_cloud(msg, time_convention=convention, time_field=time_field, topic=topic, index=index)
                if convention == "auto" and dec.n_total:
                    convention = dec.scan.time_source  # decided once, on the first non-empty cloud
                    time_field = dec.time_field
                    self.time_source = convention
                    if convention == "header":
                        self.warnings.append(
                            f"{topic}: clouds have no per-point time field (fields: {', '.join(dec.fields)}); "
                            "every point gets its message's header stamp"
                        )
                elif not self.time_source and dec.n_total:
                    self.time_source = dec.scan.time_source
                self.n_messages += 1
                self.n_points += len(dec.scan)
                if dec.n_dropped:
                    if not self.n_dropped:
                        self.warnings.append(f"{topic}: clouds contain non-finite points; they are dropped")
                    self.n_dropped += dec.n_dropped
                yield dec.scan


def iter_scans(
    bag: str | Path | BagReader,
    cfg: Config,
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> ScanIterator:
    """Stream one Scan per PointCloud2 message of ``cfg.topics.points`` (log-time filter
    ``[start_ns, end_ns)``), with ``cfg.lidar.time_convention`` / ``time_field``."""
    return ScanIterator(bag, cfg, start_ns=start_ns, end_ns=end_ns)
