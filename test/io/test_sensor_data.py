"""load_sensor_data / iter_scans on tiny bags with known content."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from kls_io_helpers import T0, TYPES, sensor_truth, write_ros1, write_truth

import kls_fusion.io.sensor_data as sensor_data
from kls_fusion.config import Config, replace
from kls_fusion.errors import BagError, MessageError
from kls_fusion.io.bags import write_bag
from kls_fusion.io.sensor_data import iter_scans, load_sensor_data
from msg_adapters.containers import Scan
from msg_adapters.imu import imu_to_msgs
from msg_adapters.pointcloud2 import scan_to_msg


@pytest.fixture(scope="module")
def truth():  # type: ignore[no-untyped-def]
    return sensor_truth(seconds=1.5)


@pytest.fixture(scope="module")
def bag(tmp_path_factory, truth) -> Path:  # type: ignore[no-untyped-def]
    return write_truth(tmp_path_factory.mktemp("sd") / "bag", truth)


def _same(data, truth) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_array_equal(data.imu.t_ns, truth.imu.t_ns)
    np.testing.assert_array_equal(data.imu.gyro, truth.imu.gyro)
    np.testing.assert_array_equal(data.imu.accel, truth.imu.accel)
    np.testing.assert_array_equal(data.gnss.t_ns, truth.gnss.t_ns)
    np.testing.assert_array_equal(data.gnss.lla, truth.gnss.lla)
    np.testing.assert_array_equal(data.gnss.status, truth.gnss.status)
    np.testing.assert_array_equal(data.frame_angles.t_ns, truth.angles.t_ns)
    np.testing.assert_array_equal(data.frame_angles.angle, truth.angles.angle)


def test_load_uses_header_stamps(bag: Path, truth) -> None:  # type: ignore[no-untyped-def]
    data = load_sensor_data(bag, Config())
    _same(data, truth)
    assert data.imu.frame_id == "imu" and data.gnss.frame_id == "gnss"
    assert data.warnings == ["/gnss/fix: 1 of 10 epochs without a fix (status < 0)"]


def test_load_ros1_and_sqlite3(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    ros1 = write_ros1(tmp_path / "r.bag", truth)
    _same(load_sensor_data(ros1, Config()), truth)
    scans = list(iter_scans(ros1, Config()))
    np.testing.assert_array_equal(scans[2].t_ns, truth.scans[2].t_ns)
    _same(load_sensor_data(write_truth(tmp_path / "s", truth, storage="sqlite3"), Config()), truth)


def test_chunked_conversion_is_identical(bag: Path, truth, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(sensor_data, "CHUNK", 7)
    _same(load_sensor_data(bag, Config()), truth)


def test_missing_required_topics(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    only_imu = write_truth(tmp_path / "a", truth, topics={"/imu/data": TYPES["/imu/data"]})
    with pytest.raises(BagError) as err:
        load_sensor_data(only_imu, Config())
    assert "/gnss/fix" in str(err.value) and "/imu/data (sensor_msgs/msg/Imu" in str(err.value)
    only_gnss = write_truth(tmp_path / "b", truth, topics={"/gnss/fix": TYPES["/gnss/fix"]})
    with pytest.raises(BagError, match="no topic /imu/data; it has: /gnss/fix"):
        load_sensor_data(only_gnss, Config())
    empty_imu = write_bag(tmp_path / "c", {"/imu/data": TYPES["/imu/data"], "/gnss/fix": TYPES["/gnss/fix"]},
                          [m for m in truth.messages if m[0] == "/gnss/fix"])
    with pytest.raises(BagError, match="/imu/data has no messages"):
        load_sensor_data(empty_imu, Config())


def test_missing_encoder_topic_is_not_an_error(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    topics = {k: TYPES[k] for k in ("/imu/data", "/gnss/fix")}
    data = load_sensor_data(write_truth(tmp_path / "b", truth, topics=topics), Config(), points=False)
    assert data.frame_angles is None
    assert any("no encoder topic /scanner/frame_angle" in w for w in data.warnings)
    np.testing.assert_array_equal(data.imu.t_ns, truth.imu.t_ns)


def test_remapped_topics_and_joint_name(tmp_path: Path, truth) -> None:  # type: ignore[no-untyped-def]
    ren = {"/imu/data": "/vz/imu", "/gnss/fix": "/rx/fix", "/scanner/frame_angle": "/vz/joint"}
    msgs = [(ren.get(t, t), ts, m) for t, ts, m in truth.messages if t in ren]
    bag = write_bag(tmp_path / "b", {ren[k]: TYPES[k] for k in ren}, msgs)
    cfg = replace(Config(), topics={"imu": "/vz/imu", "gnss": "/rx/fix", "frame_angle": "/vz/joint"})
    _same(load_sensor_data(bag, cfg, points=False), truth)
    wrong = replace(cfg, topics={"frame_joint_name": "head"})
    with pytest.raises(MessageError, match="/vz/joint.*'head'"):
        load_sensor_data(bag, wrong, points=False)


def test_nan_imu_in_bag_is_kept_for_the_cleaning_rules(tmp_path: Path, truth, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    imu = truth.imu.select(np.arange(30))
    imu.gyro[23, 2] = np.nan
    msgs = [("/imu/data", int(t) + 1000, m) for t, m in zip(imu.t_ns, imu_to_msgs(imu))]
    msgs += [m for m in truth.messages if m[0] == "/gnss/fix"]
    bag = write_bag(tmp_path / "b", {k: TYPES[k] for k in ("/imu/data", "/gnss/fix")}, msgs)
    monkeypatch.setattr(sensor_data, "CHUNK", 10)
    data = load_sensor_data(bag, Config(), points=False)
    assert len(data.imu) == 30 and np.isnan(data.imu.gyro[23, 2])  # prepare_imu drops and reports it
    np.testing.assert_array_equal(data.imu.gyro[:23], imu.gyro[:23])


def test_clock_disagreement_warns(tmp_path: Path) -> None:
    skewed = sensor_truth(seconds=1.0, gnss_log_delay_ns=-3_000_000_000)  # receiver clock 3 s ahead
    data = load_sensor_data(write_truth(tmp_path / "b", skewed), Config())
    assert any("clocks disagree" in w and "/gnss/fix" in w for w in data.warnings)


def test_time_window(bag: Path, truth) -> None:  # type: ignore[no-untyped-def]
    """The window is on log time (IMU logged 0.2 ms after its stamp), the data keep header stamps."""
    data = load_sensor_data(bag, Config(), start_ns=T0 + 500_000_000, end_ns=T0 + 1_000_000_000)
    np.testing.assert_array_equal(data.imu.t_ns, truth.imu.t_ns[200:400])
    np.testing.assert_array_equal(data.frame_angles.t_ns, truth.angles.t_ns[50:100])


def test_iter_scans_streams_clouds(bag: Path, truth) -> None:  # type: ignore[no-untyped-def]
    it = iter_scans(bag, Config())
    first = next(it)
    np.testing.assert_array_equal(first.t_ns, truth.scans[0].t_ns)
    rest = list(it)
    assert len(rest) + 1 == len(truth.scans)
    np.testing.assert_array_equal(rest[-1].xyz, truth.scans[-1].xyz.astype(np.float32))
    assert it.n_messages == len(truth.scans) and it.n_points == 50 * len(truth.scans)
    assert it.time_source == "relative_s" and it.warnings == [] and it.n_dropped == 0
    header = iter_scans(bag, replace(Config(), lidar={"time_convention": "header"}))
    assert all(np.all(s.t_ns == s.stamp_ns) for s in header) and header.time_source == "header"
    window = list(iter_scans(bag, Config(), start_ns=T0 + 400_000_000, end_ns=T0 + 700_000_000))
    assert [s.stamp_ns for s in window] == [T0 + k * 100_000_000 for k in (3, 4, 5)]
    early = iter_scans(bag, Config())
    next(early)
    early.close()  # stops the stream and closes the bag
    with pytest.raises(StopIteration):
        next(early)


def test_iter_scans_warnings_and_errors(tmp_path: Path) -> None:
    xyz = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, 5.0, 6.0]])
    scans = [Scan(t_ns=np.full(3, T0 + k), xyz=xyz, intensity=np.zeros(3, np.float32), stamp_ns=T0 + k)
             for k in range(3)]
    msgs = [("/scanner/points", T0 + k, scan_to_msg(s, time_convention="header")) for k, s in enumerate(scans)]
    bag = write_bag(tmp_path / "b", {"/scanner/points": TYPES["/scanner/points"]}, msgs)
    it = iter_scans(bag, Config())
    out = list(it)
    assert [len(s) for s in out] == [2, 2, 2] and it.n_dropped == 3
    assert it.time_source == "header"
    assert any("no per-point time field" in w for w in it.warnings)
    assert any("non-finite" in w for w in it.warnings)
    with pytest.raises(BagError, match="no topic /lidar"):
        next(iter_scans(bag, replace(Config(), topics={"points": "/lidar"})))
