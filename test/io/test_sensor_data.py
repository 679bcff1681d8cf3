"""load_sensor_data / iter_scans on tiny bags with known content."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.kls_io_helpers import T0, TYPES, sensor_truth, write_ros1, write_truth

import kls_fusion.io.sensor_data as sensor_data
from kls_fusion.config import Config, replace
from kls_fusion.errors import BagError, MessageError
from kls_fusion.io.bags import write_bag
from kls_fusion.io.sensor_data import iter_scans, load_sensor_data
from kls_fusion.types import Scan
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
    header = iter_scans(bag, replace(Config(), lidar={"point_time.convention": "header"}))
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


# ------------------------------------------------------------------ faults of the inputs

NS = 1_000_000_000


def _messages(seconds: float = 2.0, **kw):  # type: ignore[no-untyped-def]
    """A fresh truth and its messages per topic: {topic: [(log ns, msg), ...]} in stamp order."""
    t = sensor_truth(seconds=seconds, **kw)
    out: dict[str, list] = {}
    for topic, log, msg in t.messages:
        out.setdefault(topic, []).append((log, msg))
    return t, out


def _write(path: Path, by_topic, raw_edit=None) -> Path:  # type: ignore[no-untyped-def]
    """Write ``{topic: [(log, msg), ...]}``; ``raw_edit(topic, k, raw) -> raw`` may corrupt serialized bytes."""
    from kls_fusion.io.bags import BagWriter
    from msg_adapters.typesys import jazzy_typestore

    ts = jazzy_typestore()
    with BagWriter(path) as w:
        for topic in by_topic:
            w.add_topic(topic, TYPES[topic])
        for topic, rows in by_topic.items():
            for k, (log, msg) in enumerate(rows):
                raw = bytes(ts.serialize_cdr(msg, TYPES[topic]))
                if raw_edit is not None:
                    raw = raw_edit(topic, k, raw)
                w.write_raw(topic, log, raw)
    return path


def _shift(rows, start: int, dt_ns: int, *, log: bool = False) -> None:  # type: ignore[no-untyped-def]
    """Move the header stamps (and with ``log`` the log times) of rows[start:] by dt_ns, in place."""
    from msg_adapters.common import time_msg

    for k in range(start, len(rows)):
        lg, msg = rows[k]
        s = msg.header.stamp
        msg.header.stamp = time_msg(s.sec * NS + s.nanosec + dt_ns)
        rows[k] = (lg + dt_ns if log else lg, msg)


def test_imu_stamps_going_back_end_with_topic_time_jump_and_advice(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages()
    _shift(m["/imu/data"], 400, -600_000_000)  # the IMU clock is set back by 0.6 s at 1 s
    with pytest.raises(DataError) as err:
        load_sensor_data(_write(tmp_path / "b", m), Config())
    text = str(err.value)
    assert "topic /imu/data: header stamps jump back by 0.598 s at 0.998 s from the start" in text
    assert "stamp 1700000000.997500000, message 399" in text and "next stamp is 1700000000.400000000" in text
    assert "process the parts before and after it as separate bags" in text


def test_a_gnss_clock_jump_is_found_by_the_log_time(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages()
    _shift(m["/gnss/fix"], 7, 5 * NS)  # header 5 s ahead, log time as before: not an outage
    with pytest.raises(DataError, match=r"topic /gnss/fix: header stamps jump ahead by 5\.143 s .*"
                                        r"log time advanced 0\.143 s.*inputs\.clock_jump_s = 1 s"):
        load_sensor_data(_write(tmp_path / "b", m), Config())
    _, m = _messages()
    _shift(m["/gnss/fix"], 7, 5 * NS, log=True)  # header and log time: a 5 s outage, bridged
    data = load_sensor_data(_write(tmp_path / "c", m), Config())
    assert len(data.gnss) == 14


def test_encoder_and_points_faults_name_their_topic(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages()
    _shift(m["/scanner/frame_angle"], 100, -NS)
    with pytest.raises(DataError, match=r"topic /scanner/frame_angle: header stamps jump back by 0\.990 s at 0\.990 s"):
        load_sensor_data(_write(tmp_path / "a", m), Config())
    _, m = _messages()
    del m["/scanner/points"][5:11]  # 0.7 s without clouds (log time too)
    bag = _write(tmp_path / "b", m)
    assert len(load_sensor_data(bag, Config()).imu) == 800  # within inputs.max_gap.points_s = 10 s
    cfg = replace(Config(), inputs={"max_gap.points_s": 0.5})
    with pytest.raises(DataError, match=r"topic /scanner/points: no data for 0\.700 s after 0\.400 s from the start"
                                        r".*inputs\.max_gap\.points_s = 0\.5 s.*or raise inputs\.max_gap\.points_s"):
        load_sensor_data(bag, cfg)


def test_an_imu_recording_gap_beyond_the_limit_is_refused_and_small_reordering_is_not(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages(seconds=3.0)
    del m["/imu/data"][200:720]  # 1.3 s without IMU messages
    with pytest.raises(DataError, match=r"topic /imu/data: no data for 1\.302 s after 0\.498 s.*"
                                        r"inputs\.max_gap\.imu_s = 1 s"):
        load_sensor_data(_write(tmp_path / "a", m), Config())
    _, m = _messages()
    imu = m["/imu/data"]
    imu[10], imu[11] = (imu[10][0], imu[11][1]), (imu[11][0], imu[10][1])  # two messages logged out of order
    data = load_sensor_data(_write(tmp_path / "b", m), Config())
    assert any("/imu/data: 1 header stamps go backwards" in w and "0.025 s from the start" in w
               for w in data.warnings), data.warnings


def test_required_topics_follow_the_config(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages()
    m.pop("/scanner/points")
    no_points = _write(tmp_path / "a", m)
    with pytest.raises(BagError, match=r"no topic /scanner/points; it has: .*/imu/data.*set topics\.points: \"\""):
        load_sensor_data(no_points, Config())
    data = load_sensor_data(no_points, replace(Config(), topics={"points": ""}))  # a GNSS/IMU-only system
    assert len(data.imu) == 800 and "/scanner/points" not in data.report["topics"]
    m["/scanner/points"] = []
    with pytest.raises(BagError, match=r"topic /scanner/points has no messages; the bag has: .*PointCloud2, 0\)"):
        load_sensor_data(_write(tmp_path / "b", m), Config())
    m["/gnss/fix"] = []
    with pytest.raises(BagError, match=r"topic /gnss/fix has no messages; the bag has: .*NavSatFix, 0\)"):
        load_sensor_data(_write(tmp_path / "c", m), Config())
    _, m = _messages()
    for _k, (_log, msg) in enumerate(m["/scanner/points"]):  # every cloud empty
        msg.width, msg.row_step, msg.data = 0, 0, np.zeros(0, np.uint8)
    with pytest.raises(DataError, match=r"topic /scanner/points: its 20 PointCloud2 messages hold no points"):
        load_sensor_data(_write(tmp_path / "d", m), Config())


def test_isolated_bad_messages_are_left_out_and_reported_with_their_times(tmp_path: Path) -> None:
    t, m = _messages()
    m["/gnss/fix"][3][1].latitude = float("nan")  # a "fix" without a position
    m["/imu/data"][500][1].angular_velocity.x = float("inf")

    def corrupt(topic: str, k: int, raw: bytes) -> bytes:
        if (topic, k) in (("/imu/data", 100), ("/scanner/points", 4), ("/scanner/frame_angle", 20)):
            return raw[: len(raw) - 9]  # truncated
        return raw

    bag = _write(tmp_path / "b", m, corrupt)
    data = load_sensor_data(bag, Config())
    assert len(data.imu) == 799 and len(data.gnss) == 13 and len(data.frame_angles) == 199
    assert np.isinf(data.imu.gyro).any()  # kept for prepare_imu, which drops and reports it
    np.testing.assert_array_equal(data.gnss.t_ns, np.delete(t.gnss.t_ns, 3))
    np.testing.assert_array_equal(data.imu.t_ns, np.delete(t.imu.t_ns, 100))
    text = "\n".join(data.warnings)
    assert "/gnss/fix: 1 of 14 messages unusable and left out (message 3 at 0.429 s: non-finite position" in text
    assert "/imu/data: 1 of 800 messages unusable and left out (message 100 at 0.250 s: cannot read" in text
    assert "/scanner/points: 1 of 20 messages unusable and left out (message 4 at 0.400 s" in text
    assert "/scanner/frame_angle: 1 of 200 messages unusable" in text
    assert "/imu/data: 1 of 799 samples with a non-finite reading, dropped by the IMU cleaning at 1.250" in text
    rep = data.report["topics"]
    assert rep["/gnss/fix"]["skipped"] == 1 and rep["/gnss/fix"]["skipped_first"][0]["t_s"] == pytest.approx(3 / 7)
    assert rep["/scanner/points"]["points"] == 19 * 50
    it = iter_scans(bag, Config())
    scans = list(it)
    assert len(scans) == 19 and [s.index for s in it.skipped] == [4]
    assert not any("unusable" in w for w in it.warnings)  # load_sensor_data reported it already
    np.testing.assert_array_equal(scans[4].xyz, t.scans[5].xyz.astype(np.float32))


def test_a_topic_losing_more_than_the_bad_fraction_is_refused(tmp_path: Path) -> None:
    from kls_fusion.errors import DataError

    _, m = _messages()
    bag = _write(tmp_path / "b", m, lambda topic, k, raw: raw[:-9] if topic == "/imu/data" and k % 10 == 3 else raw)
    with pytest.raises(DataError, match=r"topic /imu/data: 80 of 800 messages \(10\.0 %\) are unusable, more than "
                                        r"inputs\.max_bad_fraction = 0\.05"):
        load_sensor_data(bag, Config())
    assert len(load_sensor_data(bag, replace(Config(), inputs={"max_bad_fraction": 0.2})).imu) == 720


def test_clouds_outside_the_range_limits_are_refused_before_they_make_an_empty_cloud(tmp_path: Path,
                                                                                    monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from kls_fusion.errors import DataError

    monkeypatch.setattr(sensor_data, "RANGE_SAMPLE_EVERY", 1)
    _, m = _messages()  # points ~ N(0, 20 m): most within 1 .. 80 m
    bag = _write(tmp_path / "b", m)
    data = load_sensor_data(bag, Config())
    assert data.report["topics"]["/scanner/points"]["sampled_points_within_range"] > 0.9
    with pytest.raises(DataError, match=r"topic /scanner/points: none of \d+ sampled points lies within "
                                        r"lidar\.min_range 200 m \.\. lidar\.max_range 300 m .*metres"):
        load_sensor_data(bag, replace(Config(), lidar={"min_range": 200.0, "max_range": 300.0}))
    data = load_sensor_data(bag, replace(Config(), lidar={"min_range": 55.0}))
    assert any("/scanner/points: only" in w and "of 1000 sampled points lie within lidar.min_range 55 m" in w
               for w in data.warnings), data.warnings


def test_a_cloud_the_decoder_refuses_is_left_out_while_streaming_and_reported_there(tmp_path: Path) -> None:
    t, m = _messages()
    m["/scanner/points"][7] = (m["/scanner/points"][7][0], scan_to_msg(t.scans[7], time_convention="header"))
    bag = _write(tmp_path / "b", m)
    cfg = replace(Config(), lidar={"point_time.convention": "relative_s"})
    assert load_sensor_data(bag, cfg).report["topics"]["/scanner/points"]["skipped"] == 0  # layout is fine
    it = iter_scans(bag, cfg)
    assert len(list(it)) == 19 and [s.index for s in it.skipped] == [7]
    assert any("/scanner/points: 1 of 20 messages unusable and left out (message 7: time convention "
               "'relative_s' needs a time field" in w for w in it.warnings), it.warnings


@pytest.fixture(scope="module")
def fuzz_truth():  # type: ignore[no-untyped-def]
    return _messages(seconds=1.0)


def _corrupt_bytes(raw: bytes, kind: str, at: float, value: int) -> bytes:
    k = int(at * (len(raw) - 1))
    if kind == "truncate":
        return raw[:k]
    if kind == "flip":
        return raw[:k] + bytes([value]) + raw[k + 1:]
    return raw[:k] + bytes([value] * 4) + raw[k:]  # insert


@pytest.mark.slow  # fast loop: the message-level fuzzing of test_fuzz_messages
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(sorted(TYPES)), st.integers(0, 399),
                          st.sampled_from(["truncate", "flip", "insert"]), st.floats(0, 1), st.integers(0, 255)),
                min_size=1, max_size=6))
def test_corrupted_messages_in_a_bag_are_left_out_or_refused_never_a_crash_or_a_wrong_value(
        tmp_path_factory, fuzz_truth, hits) -> None:  # type: ignore[no-untyped-def]
    from kls_fusion.errors import KlsError

    truth, m = fuzz_truth
    n_of = {topic: len(rows) for topic, rows in m.items()}
    hit = {(topic, k % n_of[topic]): (kind, at, v) for topic, k, kind, at, v in hits}

    def edit(topic: str, k: int, raw: bytes) -> bytes:
        return _corrupt_bytes(raw, *hit[(topic, k)]) if (topic, k) in hit else raw

    bag = _write(tmp_path_factory.mktemp("fz") / "b", m, edit)
    try:
        data = load_sensor_data(bag, Config())
    except KlsError:
        return
    clean = np.ones(len(truth.imu), bool)
    clean[[k for (topic, k) in hit if topic == "/imu/data"]] = False
    stamps, counts = np.unique(data.imu.t_ns, return_counts=True)
    ok = np.isin(data.imu.t_ns, truth.imu.t_ns[clean]) & np.isin(data.imu.t_ns, stamps[counts == 1])
    index = np.searchsorted(truth.imu.t_ns, data.imu.t_ns[ok])
    np.testing.assert_array_equal(data.imu.gyro[ok], truth.imu.gyro[index])  # untouched messages read right
    np.testing.assert_array_equal(data.imu.accel[ok], truth.imu.accel[index])
    assert np.isin(truth.imu.t_ns[clean], data.imu.t_ns).all()  # and none of them is lost
    good_fix = np.ones(len(truth.gnss), bool)
    good_fix[[k for (topic, k) in hit if topic == "/gnss/fix"]] = False
    assert np.isin(truth.gnss.t_ns[good_fix], data.gnss.t_ns).all()
    try:
        scans = list(iter_scans(bag, Config()))
    except KlsError:
        return
    assert len(scans) >= len(truth.scans) - sum(1 for (topic, _) in hit if topic == "/scanner/points")
