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
from kls_fusion.errors import BagError, DataError, MessageError
from kls_fusion.io.bags import BagReader
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, Scan
from msg_adapters.common import SkippedMessage, stamp_to_ns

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
    human-readable notes for the caller to log (clock problems, no-fix epochs, messages left
    out, ...); report: per topic the message count and the messages left out (index, time from
    the first IMU stamp, reason), the points topic's point count, the time faults found.
    """

    imu: ImuSamples
    gnss: GnssFixes
    frame_angles: FrameAngles | None
    warnings: list[str] = field(default_factory=list)
    report: dict[str, Any] = field(default_factory=dict)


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


def _stamp_checks(topic: str, t_ns: np.ndarray, t0_ns: int | None = None) -> list[str]:
    out = []
    if t_ns.size > 1:
        dt = np.diff(t_ns)
        back, dup = int(np.count_nonzero(dt < 0)), int(np.count_nonzero(dt == 0))
        t0 = int(t_ns[0]) if t0_ns is None else int(t0_ns)

        def at(mask: np.ndarray) -> str:
            times = t_ns[1:][mask][:5]
            more = ", ..." if np.count_nonzero(mask) > 5 else ""
            return ", ".join(f"{(int(x) - t0) * 1e-9:.3f}" for x in times.tolist()) + more + " s from the start"

        if back:
            out.append(f"{topic}: {back} header stamps go backwards (non-monotonic sensor clock or reordering; "
                       f"sorted) at {at(dt < 0)}")
        if dup:
            out.append(f"{topic}: {dup} duplicate header stamps (the first of each is kept) at {at(dt == 0)}")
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


@dataclass(frozen=True)
class _Skipped(SkippedMessage):
    """A points message left out while streaming; ``by_decoder``: it passed :func:`cloud_problem`
    but the points decoder refused it (the load pass did not see that)."""

    by_decoder: bool = False


@dataclass
class _CloudIndex:
    """What the load pass learns of the points topic (the points of every RANGE_SAMPLE_EVERY-th cloud only)."""

    t_ns: list[int] = field(default_factory=list)  # header stamps of the usable messages
    log_ns: list[int] = field(default_factory=list)
    n_points: int = 0
    n_messages: int = 0
    ranges: list[np.ndarray] = field(default_factory=list)  # ranges (m) of up to 1000 points per sampled cloud

    def sample_ranges(self, msg: Any, topic: str, index: int) -> None:
        from msg_adapters.pointcloud2 import decode_cloud

        try:
            xyz = decode_cloud(msg, time_convention="header", topic=topic, index=index).scan.xyz
        except MessageError:
            return  # ScanIterator reports it
        self.ranges.append(np.linalg.norm(xyz[:: max(1, -(-len(xyz) // 1000))], axis=1))


RANGE_SAMPLE_EVERY = 10  # the load pass checks the ranges of every 10th cloud against lidar.min/max_range


def cloud_problem(reader: BagReader, raw: bytes, msgtype: str, topic: str, index: int, t_log: int) -> tuple[Any, str]:
    """(message, '') for a usable PointCloud2, (None or message, reason) for one that is left out.

    The rule shared by the load pass and :class:`ScanIterator`: the message deserializes, its
    layout is consistent (:func:`msg_adapters.pointcloud2.cloud_fields`) and it has x, y, z.
    """
    from msg_adapters.pointcloud2 import cloud_fields

    try:
        msg = reader.deserialize(raw, msgtype, topic=topic, t_ns=t_log)
    except BagError as exc:
        return None, f"does not deserialize ({str(exc).rsplit(': ', 1)[-1]})"
    try:
        fields = cloud_fields(msg, topic=topic, index=index)
    except MessageError as exc:
        return msg, str(exc).split("): ", 1)[-1]
    missing = [c for c in "xyz" if c not in fields]
    if missing and int(msg.width) * int(msg.height):
        return msg, f"PointCloud2 lacks field(s) {', '.join(missing)} (fields: {', '.join(fields) or 'none'})"
    return msg, ""


def load_sensor_data(
    bag: str | Path | BagReader,
    cfg: Config,
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
    points: bool | None = None,
) -> SensorData:
    """Read the IMU, GNSS and encoder topics of ``cfg.topics`` from ``bag`` in one pass.

    ``start_ns``/``end_ns`` filter on log time.  Missing IMU or GNSS topic (or one of
    another type, or without messages) -> BagError naming the topic and listing the bag's
    topics; a missing encoder topic gives ``frame_angles=None`` and a warning.  ``points``:
    also check the points topic (header stamps, layout, point counts; None = when
    ``cfg.topics.points`` is set, '' meaning a GNSS/IMU-only system); a points topic that is
    missing, empty or without a usable cloud is a BagError / DataError.

    Bad messages are tolerated one at a time: a malformed message, a NavSatFix that claims a
    fix without a finite position, a non-finite encoder angle are left out; non-finite IMU
    readings are kept for ``prepare_imu`` to drop; each is reported with its time in
    ``warnings`` and ``report``.  Time faults (``kls_fusion.io.input_checks``) and topics
    that lose more than ``inputs.max_bad_fraction`` of their messages end with a DataError.
    """
    from msg_adapters.navsatfix import gnss_from_msgs
    from msg_adapters.raw import frame_angles_from_raw, imu_from_raw, stamp_or_none

    tp = cfg.topics
    with_points = bool(tp.points) if points is None else bool(points and tp.points)
    with _Opened(bag) as reader:
        warnings: list[str] = []
        topics, has_frame = _required_topics(reader, cfg, with_points, warnings)
        read_topics = topics + ([tp.points] if with_points else [])
        fmt = reader.format
        raw: dict[str, list[bytes]] = {t: [] for t in topics}
        logs: dict[str, list[int]] = {t: [] for t in topics}
        parts: dict[str, list[Any]] = {t: [] for t in topics}
        log_parts: dict[str, list[np.ndarray]] = {t: [] for t in topics}
        done = dict.fromkeys(topics, 0)
        skipped: dict[str, list[SkippedMessage]] = {t: [] for t in read_topics}
        clouds = _CloudIndex()

        def flush(topic: str) -> None:
            chunk = raw[topic]
            if not chunk:
                return
            first = done[topic]
            bad = skipped[topic]
            n_bad = len(bad)
            if topic == tp.imu:
                part: Any = imu_from_raw(chunk, fmt=fmt, topic=topic, first_index=first, skipped=bad)
            elif topic == tp.gnss:
                msgs, index = [], []
                for k, r in enumerate(chunk):
                    try:
                        msgs.append(reader.deserialize(r, NAVSATFIX_TYPE, topic=topic, t_ns=logs[topic][k]))
                        index.append(k)
                    except BagError as exc:
                        bad.append(SkippedMessage(first + k, None, f"does not deserialize "
                                                  f"({str(exc).rsplit(': ', 1)[-1]})"))
                sub: list[SkippedMessage] = []
                part = gnss_from_msgs(msgs, topic=topic, first_index=0, skipped=sub)
                bad.extend(SkippedMessage(first + index[x.index], x.t_ns, x.reason) for x in sub)
            else:
                part = frame_angles_from_raw(chunk, tp.frame_joint_name, fmt=fmt, topic=topic, first_index=first,
                                             allow_missing=True, skipped=bad)
            gone = {x.index - first for x in bad[n_bad:]}
            log = np.asarray(logs[topic], dtype=np.int64)
            if gone:
                log = log[np.setdiff1d(np.arange(len(chunk)), np.fromiter(gone, np.int64))]
            parts[topic].append(part)
            log_parts[topic].append(log)
            done[topic] += len(chunk)
            raw[topic] = []
            logs[topic] = []

        for topic, _log_ns, data, msgtype in reader.raw_messages(read_topics, start_ns, end_ns):
            if topic == tp.points and with_points:
                msg, why = cloud_problem(reader, data, msgtype, topic, clouds.n_messages, _log_ns)
                if why:
                    stamp = stamp_or_none(data, fmt) if msg is None else stamp_to_ns(msg.header.stamp)
                    skipped[topic].append(SkippedMessage(clouds.n_messages, stamp, why))
                else:
                    clouds.t_ns.append(stamp_to_ns(msg.header.stamp))
                    clouds.log_ns.append(_log_ns)
                    clouds.n_points += int(msg.width) * int(msg.height)
                    if (len(clouds.t_ns) - 1) % RANGE_SAMPLE_EVERY == 0:
                        clouds.sample_ranges(msg, topic, clouds.n_messages)
                clouds.n_messages += 1
                continue
            raw[topic].append(data)
            logs[topic].append(_log_ns)
            if len(raw[topic]) >= CHUNK:
                flush(topic)
        for topic in topics:
            flush(topic)

        def joined(topic: str, cls: Any) -> Any:
            if not parts[topic] or sum(len(p) for p in parts[topic]) == 0:
                why = "has no messages" if not done[topic] else f"has no usable message (of {done[topic]})"
                raise BagError(
                    f"bag {reader.path}: topic {topic} {why}"
                    + ("" if start_ns is None and end_ns is None else " in the requested time range")
                    + f"; the bag has: {reader.topic_list()}"
                )
            return cls.concat(parts[topic])

        imu = joined(tp.imu, ImuSamples)
        gnss = joined(tp.gnss, GnssFixes)
        frame_angles: FrameAngles | None = None
        if has_frame and parts[tp.frame_angle]:
            frame_angles = FrameAngles.concat(parts[tp.frame_angle])
            n_enc_bad = len(skipped[tp.frame_angle])
            missing = done[tp.frame_angle] - len(frame_angles) - n_enc_bad
            if len(frame_angles) == 0 and not n_enc_bad:
                raise MessageError(
                    f"topic {tp.frame_angle}: no JointState message names joint {tp.frame_joint_name!r}; "
                    "set topics.frame_joint_name"
                )
            if len(frame_angles) == 0:
                raise DataError(f"topic {tp.frame_angle}: none of {done[tp.frame_angle]} encoder messages is usable "
                                f"({skipped[tp.frame_angle][0].reason})")
            if missing:
                warnings.append(
                    f"{tp.frame_angle}: {missing} JointState messages without joint {tp.frame_joint_name!r} skipped"
                )
        topic_list = reader.topic_list()

    counts = {tp.imu: done[tp.imu], tp.gnss: done[tp.gnss]}
    if has_frame:
        counts[tp.frame_angle] = done[tp.frame_angle]
    if with_points:
        counts[tp.points] = clouds.n_messages
    logs_of = {t: np.concatenate(log_parts[t]) if log_parts[t] else np.zeros(0, np.int64) for t in topics}
    report = _check_inputs(cfg, imu, gnss, frame_angles, counts, skipped, logs_of, clouds if with_points else None,
                           topic_list, warnings)
    return SensorData(imu=imu, gnss=gnss, frame_angles=frame_angles, warnings=warnings, report=report)


def _required_topics(reader: BagReader, cfg: Config, with_points: bool, warnings: list[str]) -> tuple[list[str], bool]:
    """(topics to read besides the points, whether the encoder topic is there); BagError for a missing or
    empty required topic, naming it and listing the bag's topics."""
    tp = cfg.topics
    for topic, msgtype in ((tp.imu, IMU_TYPE), (tp.gnss, NAVSATFIX_TYPE)) + (
            ((tp.points, POINTCLOUD2_TYPE),) if with_points else ()):
        try:
            info = reader.require(topic, msgtype)
        except BagError as exc:
            if topic == tp.points:
                raise BagError(f"{exc}; for a system without LiDAR set topics.points: \"\"") from None
            raise
        if info.count == 0:
            raise BagError(f"bag {reader.path}: topic {topic} has no messages; the bag has: {reader.topic_list()}")
    topics = [tp.imu, tp.gnss]
    has_frame = tp.frame_angle in reader.topics and reader.topics[tp.frame_angle].count > 0
    if has_frame:
        reader.require(tp.frame_angle, JOINT_STATE_TYPE)
        topics.append(tp.frame_angle)
    elif not tp.frame_angle:
        warnings.append("no encoder (topics.frame_angle is empty): treating the IMU as not rotating")
    else:
        warnings.append(
            f"no encoder topic {tp.frame_angle} in the bag: treating the IMU as not rotating "
            "(no head-angle constraints)"
        )
    return topics, has_frame


def _check_inputs(
    cfg: Config,
    imu: ImuSamples,
    gnss: GnssFixes,
    frame_angles: FrameAngles | None,
    counts: dict[str, int],
    skipped: dict[str, list[SkippedMessage]],
    logs_of: dict[str, np.ndarray],
    clouds: _CloudIndex | None,
    topic_list: str,
    warnings: list[str],
) -> dict[str, Any]:
    """The load report; the messages left out and the stamp checks as ``warnings``; DataError for
    unusable points, too many bad messages, or a time fault (the earliest one)."""
    from kls_fusion.io.input_checks import (
        check_bad_fraction,
        describe_dropped,
        describe_skipped,
        skipped_report,
        stream_faults,
        time_fault_error,
    )

    tp = cfg.topics
    t0 = int(imu.t_ns[0])
    report: dict[str, Any] = {"topics": {}, "t0_stamp": t0}
    for topic, total in counts.items():
        bad = skipped[topic]
        report["topics"][topic] = {"messages": total, "skipped": len(bad), "skipped_first": skipped_report(bad, t0)}
        if bad:
            warnings.append(describe_skipped(topic, bad, t0, total))
    if clouds is not None:
        report["topics"][tp.points] |= {"points": clouds.n_points}
        if not clouds.t_ns:
            raise DataError(f"topic {tp.points}: none of {clouds.n_messages} PointCloud2 messages is usable "
                            f"({skipped[tp.points][0].reason if skipped[tp.points] else 'none in the time range'}); "
                            f"the bag has: {topic_list}")
        if clouds.n_points == 0:
            raise DataError(f"topic {tp.points}: its {len(clouds.t_ns)} PointCloud2 messages hold no points "
                            f"(width x height 0); the bag has: {topic_list}")
        _check_ranges(tp.points, clouds, cfg, warnings, report["topics"][tp.points])
    for topic, total in counts.items():
        check_bad_fraction(topic, len(skipped[topic]), total, cfg)
    finite = np.isfinite(imu.gyro).all(axis=1) & np.isfinite(imu.accel).all(axis=1)
    if not finite.all():
        warnings.append(describe_dropped(tp.imu, "samples with a non-finite reading, dropped by the IMU cleaning",
                                         imu.t_ns[~finite], t0, len(imu)))
    streams: list[tuple[str, str, np.ndarray, np.ndarray | None]] = [
        ("imu", tp.imu, imu.t_ns, logs_of[tp.imu]), ("gnss", tp.gnss, gnss.t_ns, logs_of[tp.gnss])]
    if frame_angles is not None:
        enc_log = logs_of[tp.frame_angle]  # rows of messages without the joint do not pair up
        streams.append(("encoder", tp.frame_angle, frame_angles.t_ns,
                        enc_log if len(enc_log) == len(frame_angles) else None))
    if clouds is not None:
        streams.append(("points", tp.points, np.asarray(clouds.t_ns, np.int64), np.asarray(clouds.log_ns, np.int64)))
    faults = []
    offsets: dict[str, float] = {}
    for kind, topic, stamps, log in streams:
        faults += stream_faults(stamps, cfg, kind, topic, log)
        warnings += _stamp_checks(topic, stamps, t0)
        if log is not None and len(log) == len(stamps) and kind != "points":
            offsets[topic] = float(np.median(stamps - log))
    report["time_faults"] = [f.to_dict(t0) for f in faults]
    if faults:
        faults.sort(key=lambda f: f.t_before_ns)
        raise time_fault_error(faults, t0)
    warnings += clock_offset_warnings(offsets)
    no_fix = int(np.count_nonzero(gnss.status < 0))
    if no_fix:
        warnings.append(f"{tp.gnss}: {no_fix} of {len(gnss)} epochs without a fix (status < 0)")
    return report


def _check_ranges(topic: str, clouds: _CloudIndex, cfg: Config, warnings: list[str], report: dict[str, Any]) -> None:
    """DataError when no sampled point lies within lidar.min_range..max_range (the cloud would be
    empty); a warning when fewer than 10 % do."""
    r = np.concatenate(clouds.ranges) if clouds.ranges else np.zeros(0)
    if r.size == 0:
        return
    lo, hi = cfg.lidar.min_range, cfg.lidar.max_range
    inside = float(np.mean((r >= lo) & (r <= hi)))
    report["sampled_points_within_range"] = inside
    pct = np.percentile(r, [5, 50, 95])
    spread = f"5 / 50 / 95 % of their ranges: {pct[0]:.3g} / {pct[1]:.3g} / {pct[2]:.3g} m"
    if inside == 0.0:
        raise DataError(
            f"topic {topic}: none of {r.size} sampled points lies within lidar.min_range {lo:g} m .. "
            f"lidar.max_range {hi:g} m ({spread}): the cloud would be empty; check the range limits, or the "
            "cloud's units (x, y, z must be metres)"
        )
    if inside < 0.1:
        warnings.append(f"{topic}: only {100 * inside:.1f} % of {r.size} sampled points lie within lidar.min_range "
                        f"{lo:g} m .. lidar.max_range {hi:g} m ({spread})")


class ScanIterator:
    """Iterator over the clouds of ``cfg.topics.points``: one :class:`Scan` per message.

    Streams (one message in memory at a time).  While/after iterating: ``n_messages``,
    ``n_points`` (kept), ``n_dropped`` (non-finite points removed), ``time_source`` (the
    resolved convention), ``skipped`` (unusable messages left out, :func:`cloud_problem` or a
    decoding error, with index, stamp and reason) and ``warnings`` (e.g. clouds without a
    per-point time field: the caller should tell the user that every point gets its
    message's header stamp).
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
        self.skipped: list[_Skipped] = []
        self.n_undecodable = 0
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
        convention = self.cfg.lidar.point_time.convention
        time_field = self.cfg.lidar.point_time.field_name
        with _Opened(self.bag) as reader:
            reader.require(topic, POINTCLOUD2_TYPE)
            for index, (_, t_log, raw, msgtype) in enumerate(reader.raw_messages(topic, self.start_ns, self.end_ns)):
                msg, why = cloud_problem(reader, raw, msgtype, topic, index, t_log)
                msg_bad = bool(why)
                dec = None
                if not why:
                    try:
                        dec = decode_cloud(msg, time_convention=convention, time_field=time_field, topic=topic,
                                           index=index)
                    except MessageError as exc:
                        why = str(exc).split("): ", 1)[-1]
                if dec is None:
                    self._skip(topic, index, msg, why, raw, reader.format, by_decoder=not msg_bad)
                    continue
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
            n_all = self.n_messages + len(self.skipped)
            if self.n_undecodable:  # the others were reported by load_sensor_data, by the same rule
                from kls_fusion.io.input_checks import describe_skipped

                self.warnings.append(describe_skipped(topic, [s for s in self.skipped if s.by_decoder], None, n_all))
            if n_all and self.skipped and not self.n_messages:
                raise DataError(f"topic {topic}: none of {n_all} PointCloud2 messages is usable "
                                f"({self.skipped[0].reason})")

    def _skip(self, topic: str, index: int, msg: Any, why: str, raw: bytes, fmt: str, *, by_decoder: bool) -> None:
        """Leave out an unusable message, recorded in ``skipped``: by the rule of :func:`cloud_problem`
        (``load_sensor_data`` reports those) or as the points decoder refused it (``by_decoder``)."""
        from msg_adapters.raw import stamp_or_none

        stamp = stamp_or_none(raw, fmt)
        if msg is not None:
            try:
                stamp = stamp_to_ns(msg.header.stamp)
            except (AttributeError, TypeError, ValueError):
                pass
        self.skipped.append(_Skipped(index, stamp, why, by_decoder))
        self.n_undecodable += int(by_decoder)


def iter_scans(
    bag: str | Path | BagReader,
    cfg: Config,
    *,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> ScanIterator:
    """Stream one Scan per PointCloud2 message of ``cfg.topics.points`` (log-time filter
    ``[start_ns, end_ns)``), with ``cfg.lidar.point_time`` (convention, field_name)."""
    return ScanIterator(bag, cfg, start_ns=start_ns, end_ns=end_ns)
