"""Tiny synthetic bags with known content for the I/O tests (rosbag2 MCAP/sqlite3 and ROS 1)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from kls_fusion.io.bags import write_bag
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, Scan
from msg_adapters.imu import imu_to_msgs
from msg_adapters.joint_state import frame_angles_to_msgs
from msg_adapters.navsatfix import gnss_to_msgs
from msg_adapters.pointcloud2 import scan_to_msg

NOETIC = get_typestore(Stores.ROS1_NOETIC)
T0 = 1_700_000_000_000_000_000
TYPES = {
    "/imu/data": "sensor_msgs/msg/Imu",
    "/gnss/fix": "sensor_msgs/msg/NavSatFix",
    "/scanner/frame_angle": "sensor_msgs/msg/JointState",
    "/scanner/points": "sensor_msgs/msg/PointCloud2",
}


@dataclass
class Truth:
    imu: ImuSamples
    gnss: GnssFixes
    angles: FrameAngles
    scans: list[Scan]
    messages: list[tuple[str, int, Any]]  # (topic, log time, msg)


def sensor_truth(
    *,
    seconds: float = 2.0,
    imu_rate: float = 400.0,
    gnss_rate: float = 7.0,
    angle_rate: float = 100.0,
    cloud_rate: float = 10.0,
    points: int = 50,
    imu_log_delay_ns: int = 200_000,
    gnss_log_delay_ns: int = 40_000_000,
    seed: int = 0,
) -> Truth:
    """Synthetic IMU/GNSS/encoder/cloud streams; log time = header stamp + a per-topic delay."""
    rng = np.random.default_rng(seed)
    n = int(seconds * imu_rate)
    t_imu = T0 + np.round(np.arange(n) * 1e9 / imu_rate).astype(np.int64)
    imu = ImuSamples(t_ns=t_imu, gyro=rng.normal(size=(n, 3)), accel=rng.normal(size=(n, 3)) + [0, 0, 9.81],
                     frame_id="imu")
    m = int(seconds * gnss_rate)
    t_g = T0 + np.round(np.arange(m) * 1e9 / gnss_rate).astype(np.int64)
    status = np.full(m, 2, np.int8)
    status[1] = -1
    gnss = GnssFixes(t_ns=t_g, lla=np.c_[48.1 + rng.normal(size=m) * 1e-6, np.full(m, 11.5), np.full(m, 520.0)],
                     cov=np.tile(np.diag([1e-4, 1e-4, 4e-4]), (m, 1, 1)), status=status,
                     cov_type=np.full(m, 2, np.int8), frame_id="gnss")
    k = int(seconds * angle_rate)
    t_a = T0 + np.round(np.arange(k) * 1e9 / angle_rate).astype(np.int64)
    angles = FrameAngles(t_ns=t_a, angle=np.unwrap(np.arange(k) * 0.05) % (2 * np.pi))
    scans = []
    c = int(seconds * cloud_rate)
    for j in range(c):
        stamp = T0 + int(j * 1e9 / cloud_rate)
        offs = np.sort(rng.integers(0, int(1e9 / cloud_rate), points))
        scans.append(Scan(t_ns=stamp + offs, xyz=rng.normal(size=(points, 3)) * 20,
                          intensity=rng.random(points).astype(np.float32), stamp_ns=stamp))
    msgs: list[tuple[str, int, Any]] = []
    msgs += [("/imu/data", int(t) + imu_log_delay_ns, x) for t, x in zip(t_imu, imu_to_msgs(imu))]
    msgs += [("/gnss/fix", int(t) + gnss_log_delay_ns, x) for t, x in zip(t_g, gnss_to_msgs(gnss))]
    msgs += [("/scanner/frame_angle", int(t) + 300_000, x) for t, x in zip(t_a, frame_angles_to_msgs(angles))]
    msgs += [("/scanner/points", s.stamp_ns + int(1e9 / cloud_rate) + 1_000_000, scan_to_msg(s)) for s in scans]
    return Truth(imu=imu, gnss=gnss, angles=angles, scans=scans, messages=msgs)


def write_truth(path: Path, truth: Truth, *, storage: str = "mcap", topics: dict[str, str] | None = None) -> Path:
    """Write the truth's messages (only those of ``topics``, default all four) as rosbag2."""
    topics = TYPES if topics is None else topics
    return write_bag(path, topics, [m for m in truth.messages if m[0] in topics], storage=storage)


def to_noetic(msg: Any) -> Any:
    """A Jazzy rosbags message rebuilt with ROS 1 Noetic classes (Header gains ``seq``)."""
    cls = NOETIC.types[msg.__msgtype__]
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name == "seq":
            kwargs["seq"] = 0
            continue
        v = getattr(msg, f.name)
        if hasattr(v, "__msgtype__"):
            v = to_noetic(v)
        elif isinstance(v, list) and v and hasattr(v[0], "__msgtype__"):
            v = [to_noetic(x) for x in v]
        kwargs[f.name] = v
    return cls(**kwargs)


def write_ros1(path: Path, truth: Truth, topics: dict[str, str] | None = None) -> Path:
    """Write the truth's messages as a ROS 1 bag (log-time order, as rosbag record would)."""
    from rosbags.rosbag1 import Writer

    topics = TYPES if topics is None else topics
    with Writer(path) as writer:
        conns = {t: writer.add_connection(t, mt, typestore=NOETIC) for t, mt in topics.items()}
        for topic, t_ns, msg in sorted((m for m in truth.messages if m[0] in topics), key=lambda m: m[1]):
            writer.write(conns[topic], t_ns, NOETIC.serialize_ros1(to_noetic(msg), topics[topic]))
    return path


def set_stamp(raw: bytes, t_ns: int) -> bytes:
    """Serialized CDR message (header first) with its header stamp set to ``t_ns``."""
    import struct

    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    end = "<" if raw[1] == 1 else ">"
    return raw[:4] + struct.pack(end + "iI", sec, nsec) + raw[12:]


def stamp_of(raw: bytes) -> int:
    """Header stamp (ns) of a serialized CDR message."""
    import struct

    end = "<" if raw[1] == 1 else ">"
    sec, nsec = struct.unpack_from(end + "iI", raw, 4)
    return sec * 1_000_000_000 + nsec


def rewrite_bag(src: Path, dst: Path, edit: Any = None, *, drop_topics: tuple[str, ...] = (),
                empty_topics: tuple[str, ...] = ()) -> Path:
    """Copy bag ``src`` to ``dst`` (MCAP) message by message, raw.

    ``edit(topic, index_in_topic, log_ns, raw) -> raw | None`` may change or drop (None) a
    message; ``drop_topics`` are left out entirely, ``empty_topics`` are kept without messages.
    """
    from kls_fusion.io.bags import BagReader, BagWriter

    counts: dict[str, int] = {}
    with BagReader(src) as reader, BagWriter(dst) as writer:
        for topic, info in reader.topics.items():
            if topic not in drop_topics:
                writer.add_topic(topic, info.msgtype)
        for topic, t_log, raw, _ in reader.raw_messages():
            if topic in drop_topics or topic in empty_topics:
                continue
            k = counts.get(topic, 0)
            counts[topic] = k + 1
            out = bytes(raw) if edit is None else edit(topic, k, t_log, bytes(raw))
            if out is not None:
                writer.write_raw(topic, t_log, out)
    return dst
