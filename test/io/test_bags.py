"""Bag round trips (rosbag2 MCAP and sqlite3, ROS 1), streaming order, filters, bad bags."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support.kls_io_helpers import T0, TYPES, sensor_truth, write_ros1, write_truth

from kls_fusion.errors import BagError
from kls_fusion.io.bags import BagReader, BagWriter, write_bag
from msg_adapters.imu import imu_from_msgs, imu_to_msgs
from msg_adapters.navsatfix import gnss_from_msgs
from msg_adapters.pointcloud2 import scan_from_msg
from msg_adapters.raw import imu_from_raw
from msg_adapters.typesys import jazzy_typestore

STORAGES = ["mcap", "sqlite3"]


@pytest.fixture(scope="module")
def truth():  # type: ignore[no-untyped-def]
    return sensor_truth(seconds=1.0)


def _data_file(bag: Path) -> Path:
    return next(p for p in bag.iterdir() if p.name != "metadata.yaml")


@pytest.mark.parametrize("storage", STORAGES)
def test_roundtrip_rosbag2(tmp_path: Path, truth, storage: str) -> None:  # type: ignore[no-untyped-def]
    bag = write_truth(tmp_path / "bag", truth, storage=storage)
    with BagReader(bag) as reader:
        assert reader.format == "cdr"
        topics = reader.topics
        assert {k: v.msgtype for k, v in topics.items()} == TYPES
        assert topics["/imu/data"].count == len(truth.imu)
        assert topics["/scanner/points"].count == len(truth.scans)
        assert reader.message_count == len(truth.messages)
        assert reader.start_ns == min(m[1] for m in truth.messages)
        # streaming, merged over topics, in log-time order
        got = list(reader.messages(["/imu/data", "/gnss/fix"]))
        logs = [t for _, t, _ in got]
        assert logs == sorted(logs)
        imu = imu_from_msgs([m for tp, _, m in got if tp == "/imu/data"])
        np.testing.assert_array_equal(imu.t_ns, truth.imu.t_ns)  # header stamps, not log times
        np.testing.assert_array_equal(imu.gyro, truth.imu.gyro)
        gnss = gnss_from_msgs([m for tp, _, m in got if tp == "/gnss/fix"])
        np.testing.assert_array_equal(gnss.lla, truth.gnss.lla)
        scans = [scan_from_msg(m) for _, _, m in reader.messages("/scanner/points")]
        np.testing.assert_array_equal(scans[3].t_ns, truth.scans[3].t_ns)
        np.testing.assert_array_equal(scans[3].xyz, truth.scans[3].xyz.astype(np.float32))
        raws = [(r, mt) for _, _, r, mt in reader.raw_messages("/imu/data")]
        assert {mt for _, mt in raws} == {"sensor_msgs/msg/Imu"}
        np.testing.assert_array_equal(imu_from_raw([r for r, _ in raws]).accel, truth.imu.accel)
    # a bare storage file is a bag too
    with BagReader(_data_file(bag)) as reader:
        assert reader.topics["/gnss/fix"].count == len(truth.gnss)


def test_time_window_filters_log_time(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    bag = write_truth(tmp_path / "bag", truth)
    lo, hi = T0 + 200_000_000, T0 + 300_000_000
    with BagReader(bag) as reader:
        logs = [t for _, t, _, _ in reader.raw_messages("/imu/data", lo, hi)]
    expect = [m[1] for m in truth.messages if m[0] == "/imu/data" and lo <= m[1] < hi]
    assert logs == expect and len(expect) == 40


def test_ros1_bag(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    bag = write_ros1(tmp_path / "run.bag", truth)
    with BagReader(bag) as reader:
        assert reader.format == "ros1"
        assert reader.topics["/imu/data"].count == len(truth.imu)
        msgs = [m for _, _, m in reader.messages("/imu/data")]
        np.testing.assert_array_equal(imu_from_msgs(msgs).gyro, truth.imu.gyro)
        raws = [r for _, _, r, _ in reader.raw_messages("/imu/data")]
        fast = imu_from_raw(raws, fmt="ros1")
        np.testing.assert_array_equal(fast.t_ns, truth.imu.t_ns)
        np.testing.assert_array_equal(fast.accel, truth.imu.accel)
        assert reader.has_header("sensor_msgs/msg/PointCloud2")


def test_missing_topic_lists_available(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    bag = write_truth(tmp_path / "bag", truth, topics={"/imu/data": TYPES["/imu/data"]})
    with BagReader(bag) as reader:
        with pytest.raises(BagError) as err:
            list(reader.messages(["/imu/data", "/gnss/fix"]))
        text = str(err.value)
        assert str(bag) in text and "/gnss/fix" in text and "/imu/data (sensor_msgs/msg/Imu, 400)" in text
        with pytest.raises(BagError, match="has type sensor_msgs/msg/Imu, expected sensor_msgs/msg/NavSatFix"):
            reader.require("/imu/data", "sensor_msgs/msg/NavSatFix")


@pytest.mark.parametrize("storage", STORAGES)
def test_truncated_bag(tmp_path: Path, truth, storage: str) -> None:  # type: ignore[no-untyped-def]
    bag = write_truth(tmp_path / "bag", truth, storage=storage)
    data = _data_file(bag)
    content = data.read_bytes()
    data.write_bytes(content[: len(content) // 2])
    with pytest.raises(BagError) as err:
        with BagReader(bag) as reader:
            for _ in reader.messages("/imu/data"):
                pass
    assert str(bag) in str(err.value)


def test_not_a_bag(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="does not exist"):
        BagReader(tmp_path / "nothing").open()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(BagError, match="cannot open bag .*junk.mcap"):
        BagReader(junk).open()
    with pytest.raises(BagError, match="not open"):
        _ = BagReader(junk).topics


def test_writer_errors(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    bag = write_truth(tmp_path / "bag", truth, topics={"/imu/data": TYPES["/imu/data"]})
    with pytest.raises(BagError, match="exists already"):
        BagWriter(bag).open()
    with pytest.raises(BagError, match="storage"):
        BagWriter(tmp_path / "x", storage="rosbag3")
    with BagWriter(tmp_path / "w") as writer:
        with pytest.raises(BagError, match="/nope was not added"):
            writer.write("/nope", 1, truth.imu)
        writer.add_topic("/imu/data", "sensor_msgs/msg/Imu")
        with pytest.raises(BagError, match="already added as sensor_msgs/msg/Imu"):
            writer.add_topic("/imu/data", "sensor_msgs/msg/NavSatFix")
        with pytest.raises(BagError, match="cannot serialize.*/imu/data"):
            writer.write("/imu/data", 1, "not a message")
        writer.add_topic("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        raw = bytes(jazzy_typestore().serialize_cdr(imu_to_msgs(truth.imu.select(np.arange(1)))[0],
                                                    "sensor_msgs/msg/Imu"))
        writer.write_raw("/imu/data", 5, raw)
    with BagReader(tmp_path / "w") as reader:
        assert reader.topics["/imu/data"].count == 1 and reader.topics["/tf_static"].count == 0


def test_write_bag_sorts_on_read(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    msgs = [m for m in truth.messages if m[0] == "/imu/data"][:20][::-1]  # written newest first
    write_bag(tmp_path / "b", {"/imu/data": TYPES["/imu/data"]}, msgs)
    with BagReader(tmp_path / "b") as reader:
        logs = [t for _, t, _, _ in reader.raw_messages()]
    assert logs == sorted(m[1] for m in msgs)
