"""Message <-> numpy round trips through rosbags CDR serialization, raw fast paths, bad input."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from rosbags.typesys import Stores, get_typestore
from support.rclpy_standin import FakeRclpyTypes

from kls_fusion.errors import MessageError
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples
from msg_adapters.builders import (
    Diagnostic,
    diagnostic_array,
    odometry_msg,
    odometry_msgs,
    path_msg,
    pose_stamped_msg,
    tf_message,
)
from msg_adapters.imu import imu_from_msgs, imu_to_msgs
from msg_adapters.joint_state import frame_angles_from_msgs, frame_angles_to_msgs
from msg_adapters.navsatfix import gnss_from_msgs, gnss_to_msgs
from msg_adapters.poses import (
    diagnostics_from_msg,
    poses_from_odometry,
    poses_from_path,
    poses_from_pose_stamped,
    poses_from_tf,
)
from msg_adapters.raw import cloud_size, frame_angles_from_raw, header_stamp, imu_from_raw, navsat_status
from msg_adapters.typesys import jazzy_typestore

TS = jazzy_typestore()
NOETIC = get_typestore(Stores.ROS1_NOETIC)
FAKE = FakeRclpyTypes()

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
stamps = st.integers(min_value=0, max_value=2**31 * 10**9 - 1)


def cdr(msg: object, typename: str, little: bool = True) -> bytes:
    return bytes(TS.serialize_cdr(msg, typename, little_endian=little))


def roundtrip(msg: object, typename: str, little: bool = True) -> object:
    return TS.deserialize_cdr(cdr(msg, typename, little), typename)


@st.composite
def imu_samples(draw: st.DrawFn) -> ImuSamples:
    n = draw(st.integers(0, 12))
    t = np.array(draw(st.lists(stamps, min_size=n, max_size=n)), dtype=np.int64)
    g = draw(hnp.arrays(np.float64, (n, 3), elements=finite))
    a = draw(hnp.arrays(np.float64, (n, 3), elements=finite))
    return ImuSamples(t_ns=t, gyro=g, accel=a)


# ---------------------------------------------------------------------------------- Imu
@settings(max_examples=40, deadline=None)
@given(imu_samples(), st.booleans())
def test_imu_roundtrip_cdr_and_raw(samples: ImuSamples, little: bool) -> None:
    msgs = imu_to_msgs(samples, frame_id="imu_link")
    raws = [cdr(m, "sensor_msgs/msg/Imu", little) for m in msgs]
    back = imu_from_msgs([TS.deserialize_cdr(r, "sensor_msgs/msg/Imu") for r in raws])
    fast = imu_from_raw(raws)
    for out in (back, fast):
        np.testing.assert_array_equal(out.t_ns, samples.t_ns)
        np.testing.assert_array_equal(out.gyro, samples.gyro)
        np.testing.assert_array_equal(out.accel, samples.accel)
    if len(samples):
        assert back.frame_id == fast.frame_id == "imu_link"
        assert msgs[0].orientation_covariance[0] == -1.0  # REP-145: no orientation


def test_imu_raw_mixed_layouts_match_deserialization() -> None:
    """frame_id lengths differ between messages: groups by layout, same result in order."""
    rng = np.random.default_rng(3)
    n = 60
    samples = ImuSamples(t_ns=np.arange(n, dtype=np.int64) * 2_500_000 + 10**18, gyro=rng.normal(size=(n, 3)),
                         accel=rng.normal(size=(n, 3)))
    msgs = imu_to_msgs(samples)
    for k, m in enumerate(msgs):
        m.header.frame_id = "i" * (k % 7)  # 7 layouts, some with equal length but other padding
    raws = [cdr(m, "sensor_msgs/msg/Imu", little=(k % 3 != 0)) for k, m in enumerate(msgs)]
    fast = imu_from_raw(raws)
    np.testing.assert_array_equal(fast.t_ns, samples.t_ns)
    np.testing.assert_array_equal(fast.gyro, samples.gyro)
    np.testing.assert_array_equal(fast.accel, samples.accel)


def test_imu_raw_many_layouts_beyond_group_limit() -> None:
    n = 40
    samples = ImuSamples(t_ns=np.arange(n, dtype=np.int64) + 5, gyro=np.arange(3 * n, dtype=float).reshape(n, 3),
                         accel=-np.arange(3 * n, dtype=float).reshape(n, 3))
    msgs = imu_to_msgs(samples)
    for k, m in enumerate(msgs):
        m.header.frame_id = "f" * k  # every message its own layout
    fast = imu_from_raw([cdr(m, "sensor_msgs/msg/Imu") for m in msgs])
    np.testing.assert_array_equal(fast.gyro, samples.gyro)
    np.testing.assert_array_equal(fast.t_ns, samples.t_ns)


def _ros1_imu(t_ns: int, frame: str, g: list[float], a: list[float], seq: int) -> bytes:
    T = NOETIC.types
    v = T["geometry_msgs/msg/Vector3"]
    msg = T["sensor_msgs/msg/Imu"](
        header=T["std_msgs/msg/Header"](seq=seq, stamp=T["builtin_interfaces/msg/Time"](
            sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=v(x=g[0], y=g[1], z=g[2]),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=v(x=a[0], y=a[1], z=a[2]),
        linear_acceleration_covariance=np.zeros(9))
    return bytes(NOETIC.serialize_ros1(msg, "sensor_msgs/msg/Imu"))


def test_imu_raw_ros1() -> None:
    rng = np.random.default_rng(1)
    g, a = rng.normal(size=(9, 3)), rng.normal(size=(9, 3))
    t = [1_600_000_000_123_456_789 + k * 2_500_000 for k in range(9)]
    raws = [_ros1_imu(t[k], "imu" if k < 5 else "imu_frame", g[k].tolist(), a[k].tolist(), seq=k) for k in range(9)]
    out = imu_from_raw(raws, fmt="ros1")
    np.testing.assert_array_equal(out.t_ns, t)
    np.testing.assert_array_equal(out.gyro, g)
    np.testing.assert_array_equal(out.accel, a)
    assert header_stamp(raws[6], "ros1") == (t[6], "imu_frame")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("fast", [False, True])
def test_imu_non_finite_names_topic_index_stamp(bad: float, fast: bool) -> None:
    samples = ImuSamples(t_ns=np.array([10**18, 10**18 + 2_500_000, 10**18 + 5_000_000]),
                         gyro=np.zeros((3, 3)), accel=np.zeros((3, 3)))
    samples.accel[2, 1] = bad
    msgs = imu_to_msgs(samples)
    with pytest.raises(MessageError) as err:
        if fast:
            imu_from_raw([cdr(m, "sensor_msgs/msg/Imu") for m in msgs], topic="/imu/data", first_index=100)
        else:
            imu_from_msgs(msgs, topic="/imu/data", first_index=100)
    text = str(err.value)
    assert "/imu/data" in text and "message 102" in text and "1000000000.005000000" in text


def test_imu_raw_truncated_message() -> None:
    raw = cdr(imu_to_msgs(ImuSamples(t_ns=np.array([7]), gyro=np.zeros((1, 3)), accel=np.zeros((1, 3))))[0],
              "sensor_msgs/msg/Imu")
    with pytest.raises(MessageError, match="/imu.*message 0"):
        imu_from_raw([raw[:-40]], topic="/imu")


# ---------------------------------------------------------------------------- NavSatFix
@st.composite
def gnss_fixes(draw: st.DrawFn) -> GnssFixes:
    n = draw(st.integers(0, 8))
    t = np.array(draw(st.lists(stamps, min_size=n, max_size=n)), dtype=np.int64)
    lat = draw(hnp.arrays(np.float64, n, elements=st.floats(-90, 90)))
    lon = draw(hnp.arrays(np.float64, n, elements=st.floats(-180, 180)))
    h = draw(hnp.arrays(np.float64, n, elements=st.floats(-500, 9000)))
    cov = draw(hnp.arrays(np.float64, (n, 3, 3), elements=st.floats(0, 100)))
    status = np.array(draw(st.lists(st.integers(-2, 2), min_size=n, max_size=n)), dtype=np.int8)
    ctype = np.array(draw(st.lists(st.integers(0, 3), min_size=n, max_size=n)), dtype=np.int8)
    return GnssFixes(t_ns=t, lla=np.c_[lat, lon, h].reshape(n, 3), cov=cov, status=status, cov_type=ctype)


@settings(max_examples=40, deadline=None)
@given(gnss_fixes(), st.booleans())
def test_navsatfix_roundtrip_cdr(fixes: GnssFixes, little: bool) -> None:
    msgs = [roundtrip(m, "sensor_msgs/msg/NavSatFix", little) for m in gnss_to_msgs(fixes, frame_id="antenna")]
    back = gnss_from_msgs(msgs)
    np.testing.assert_array_equal(back.t_ns, fixes.t_ns)
    np.testing.assert_array_equal(back.lla, fixes.lla)
    np.testing.assert_array_equal(back.cov, fixes.cov)  # row-major ENU 3x3
    np.testing.assert_array_equal(back.status, fixes.status)
    np.testing.assert_array_equal(back.cov_type, fixes.cov_type)
    raws = [cdr(m, "sensor_msgs/msg/NavSatFix", little) for m in msgs]
    assert [navsat_status(r) for r in raws] == list(zip(fixes.t_ns.tolist(), fixes.status.tolist()))


def _fixes(status: list[int], lat: list[float]) -> GnssFixes:
    n = len(status)
    return GnssFixes(t_ns=np.arange(n, dtype=np.int64) * 142_857_143 + 10**18,
                     lla=np.c_[lat, np.full(n, 11.0), np.full(n, 500.0)], cov=np.tile(np.eye(3), (n, 1, 1)),
                     status=np.array(status, np.int8), cov_type=np.full(n, 2, np.int8))


def test_navsatfix_nan_without_fix_is_kept() -> None:
    back = gnss_from_msgs(gnss_to_msgs(_fixes([2, -1, 2], [48.0, np.nan, 48.0])))
    assert np.isnan(back.lla[1, 0]) and back.status[1] == -1
    assert np.isfinite(back.lla[[0, 2]]).all()


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_navsatfix_non_finite_with_fix_raises(bad: float) -> None:
    msgs = gnss_to_msgs(_fixes([2, 2, 0], [48.0, 48.0, bad]))
    with pytest.raises(MessageError) as err:
        gnss_from_msgs(msgs, topic="/gnss/fix")
    assert "/gnss/fix" in str(err.value) and "message 2" in str(err.value)
    assert "1000000000.285714286" in str(err.value)


def test_navsatfix_non_finite_covariance() -> None:
    fixes = _fixes([2, 2], [48.0, 48.0])
    fixes.cov[1, 0, 0] = np.nan
    with pytest.raises(MessageError, match="message 1.*covariance"):
        gnss_from_msgs(gnss_to_msgs(fixes), topic="/gnss/fix")
    fixes.cov_type[1] = 0  # unknown covariance: entries ignored, set to 0
    back = gnss_from_msgs(gnss_to_msgs(fixes))
    assert back.cov[1, 0, 0] == 0.0 and back.cov[1, 1, 1] == 1.0


# --------------------------------------------------------------------------- JointState
@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(stamps, st.floats(-1e3, 1e3)), max_size=10), st.booleans())
def test_joint_state_roundtrip_cdr_and_raw(rows: list[tuple[int, float]], little: bool) -> None:
    angles = FrameAngles(t_ns=np.array([r[0] for r in rows], dtype=np.int64), angle=np.array([r[1] for r in rows]))
    msgs = [roundtrip(m, "sensor_msgs/msg/JointState", little) for m in frame_angles_to_msgs(angles)]
    back = frame_angles_from_msgs(msgs)
    np.testing.assert_array_equal(back.t_ns, angles.t_ns)
    np.testing.assert_array_equal(back.angle, angles.angle)
    if rows:
        fast = frame_angles_from_raw([cdr(m, "sensor_msgs/msg/JointState", little) for m in msgs])
        np.testing.assert_array_equal(fast.t_ns, angles.t_ns)
        np.testing.assert_array_equal(fast.angle, angles.angle)


def _joint_msg(t_ns: int, names: list[str], pos: list[float], frame: str = "base") -> object:
    T = TS.types
    return T["sensor_msgs/msg/JointState"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9,
                                                                               nanosec=t_ns % 10**9), frame_id=frame),
        name=names, position=np.array(pos, dtype=float), velocity=np.zeros(0), effort=np.zeros(0))


def test_joint_state_other_joints_and_orders() -> None:
    msgs = [
        _joint_msg(1_000, ["frame"], [0.5]),
        _joint_msg(2_000, ["wheel"], [9.0]),  # another joint group on the same topic: skipped
        _joint_msg(3_000, ["wheel", "frame"], [9.0, 0.75], frame="b"),
        _joint_msg(4_000, ["frame", "wheel"], [1.0, 9.0]),
    ]
    raws = [cdr(m, "sensor_msgs/msg/JointState") for m in msgs]
    for out in (frame_angles_from_msgs(msgs), frame_angles_from_raw(raws)):
        np.testing.assert_array_equal(out.t_ns, [1_000, 3_000, 4_000])
        np.testing.assert_array_equal(out.angle, [0.5, 0.75, 1.0])
    ros1 = [bytes(NOETIC.serialize_ros1(NOETIC.types["sensor_msgs/msg/JointState"](
        header=NOETIC.types["std_msgs/msg/Header"](seq=k, stamp=m.header.stamp, frame_id=m.header.frame_id),
        name=m.name, position=m.position, velocity=m.velocity, effort=m.effort), "sensor_msgs/msg/JointState"))
        for k, m in enumerate(msgs)]
    out = frame_angles_from_raw(ros1, fmt="ros1")
    np.testing.assert_array_equal(out.angle, [0.5, 0.75, 1.0])


def test_joint_state_errors() -> None:
    msgs = [_joint_msg(1_000, ["wheel"], [1.0]), _joint_msg(2_000, ["steer"], [1.0])]
    raws = [cdr(m, "sensor_msgs/msg/JointState") for m in msgs]
    for fn, arg in ((frame_angles_from_msgs, msgs), (frame_angles_from_raw, raws)):
        with pytest.raises(MessageError, match=r"/scanner/frame_angle.*'frame'.*steer, wheel"):
            fn(arg, "frame", topic="/scanner/frame_angle")
        assert len(fn(arg, "frame", allow_missing=True)) == 0
    short = [_joint_msg(5_000_000_000, ["frame", "x"], [])]
    short_raw = [cdr(short[0], "sensor_msgs/msg/JointState")]
    for fn, arg in ((frame_angles_from_msgs, short), (frame_angles_from_raw, short_raw)):
        with pytest.raises(MessageError, match=r"/enc, message 0 \(stamp 5.000000000\).*0 positions"):
            fn(arg, "frame", topic="/enc")
    nan = [_joint_msg(1, ["frame"], [0.0]), _joint_msg(2, ["frame"], [np.nan])]
    nan_raw = [cdr(m, "sensor_msgs/msg/JointState") for m in nan]
    for fn, arg in ((frame_angles_from_msgs, nan), (frame_angles_from_raw, nan_raw)):
        with pytest.raises(MessageError, match="message 1.*non-finite"):
            fn(arg, "frame", topic="/enc")


# ------------------------------------------------------------------------------ builders
def _poses(n: int, seed: int = 0) -> PoseSamples:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    a = rng.normal(size=(n, 6, 6))
    return PoseSamples(t_ns=10**18 + np.arange(n, dtype=np.int64) * 5_000_000, p=rng.normal(size=(n, 3)) * 100,
                       q=q, cov=a @ a.transpose(0, 2, 1), frame="map", child="imu")


@pytest.mark.parametrize("little", [True, False])
def test_odometry_and_pose_roundtrip(little: bool) -> None:
    poses = _poses(7)
    msgs = [roundtrip(m, "nav_msgs/msg/Odometry", little) for m in odometry_msgs(poses)]
    back = poses_from_odometry(msgs)
    np.testing.assert_array_equal(back.t_ns, poses.t_ns)
    np.testing.assert_array_equal(back.p, poses.p)
    np.testing.assert_array_equal(back.q, poses.q)
    np.testing.assert_array_equal(back.cov, poses.cov)
    assert (back.frame, back.child) == ("map", "imu")
    odo = roundtrip(odometry_msg(5, [1, 2, 3], [0, 0, 0, 1], v=[1.0, 2.0, 3.0], w=[0.1, 0.2, 0.3]),
                    "nav_msgs/msg/Odometry")
    assert (odo.twist.twist.linear.y, odo.twist.twist.angular.z) == (2.0, 0.3)
    ps = [roundtrip(pose_stamped_msg(int(t), p, q), "geometry_msgs/msg/PoseStamped")
          for t, p, q in zip(poses.t_ns, poses.p, poses.q)]
    back = poses_from_pose_stamped(ps)
    np.testing.assert_array_equal(back.p, poses.p)
    np.testing.assert_array_equal(back.q, poses.q)


def test_path_decimation_keeps_last() -> None:
    poses = _poses(11)
    msg = roundtrip(path_msg(poses, decimation=4), "nav_msgs/msg/Path")
    back = poses_from_path(msg)
    np.testing.assert_array_equal(back.t_ns, poses.t_ns[[0, 4, 8, 10]])
    np.testing.assert_array_equal(back.p, poses.p[[0, 4, 8, 10]])
    assert msg.header.frame_id == "map"
    assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == int(poses.t_ns[-1])


def test_tf_message_roundtrip() -> None:
    poses = _poses(4)
    msgs = []
    for k in range(4):
        tf = [(int(poses.t_ns[k]), "map", "imu", poses.p[k], poses.q[k]),
              (int(poses.t_ns[k]), "map", "base_link", -poses.p[k], poses.q[k])]
        msgs.append(roundtrip(tf_message(tf), "tf2_msgs/msg/TFMessage"))
    imu = poses_from_tf(msgs, "map", "imu")
    base = poses_from_tf(msgs, "map", "base_link")
    np.testing.assert_array_equal(imu.p, poses.p)
    np.testing.assert_array_equal(base.p, -poses.p)
    np.testing.assert_array_equal(imu.q, poses.q)
    with pytest.raises(MessageError, match="map->base_link, map->imu"):
        poses_from_tf(msgs, "map", "scanner")


def test_diagnostic_array_roundtrip() -> None:
    statuses = [Diagnostic("kls: gnss", "WARN", "float only", "rx1", {"sigma_h": 0.031, "fixed": False}),
                {"name": "kls: imu", "level": 0, "values": {"rate": 400.0}}]
    msg = roundtrip(diagnostic_array(10**18, statuses), "diagnostic_msgs/msg/DiagnosticArray")
    back = diagnostics_from_msg(msg)
    assert back[0] == Diagnostic("kls: gnss", 1, "float only", "rx1", {"sigma_h": "0.031", "fixed": "False"})
    assert back[1].level == 0 and back[1].values == {"rate": "400.0"}
    with pytest.raises(MessageError, match="level"):
        diagnostic_array(0, [Diagnostic("x", "BAD")])


def test_header_readers_on_raw_cloud() -> None:
    from kls_fusion.types import Scan
    from msg_adapters.pointcloud2 import scan_to_msg

    scan = Scan(t_ns=np.full(6, 3 * 10**9 + 7), xyz=np.ones((6, 3)), intensity=np.zeros(6, np.float32),
                stamp_ns=3 * 10**9 + 7)
    for little in (True, False):
        raw = cdr(scan_to_msg(scan, frame_id="vz600i"), "sensor_msgs/msg/PointCloud2", little)
        assert cloud_size(raw) == (3 * 10**9 + 7, 6)
        assert header_stamp(raw) == (3 * 10**9 + 7, "vz600i")


# ------------------------------------------------------------------ rclpy-shaped classes
def test_adapters_on_rclpy_shaped_classes() -> None:
    """Builders produce, and readers accept, rclpy-style classes (array.array, bytes, optional kwargs)."""
    rng = np.random.default_rng(5)
    imu = ImuSamples(t_ns=np.array([1, 2, 3], np.int64) * 10**9, gyro=rng.normal(size=(3, 3)),
                     accel=rng.normal(size=(3, 3)))
    msgs = imu_to_msgs(imu, types=FAKE)
    assert type(msgs[0]).__module__ != "rosbags"
    back = imu_from_msgs(msgs)
    np.testing.assert_array_equal(back.gyro, imu.gyro)

    fixes = _fixes([2, 1], [48.0, 48.1])
    back_g = gnss_from_msgs(gnss_to_msgs(fixes, types=FAKE))
    np.testing.assert_array_equal(back_g.lla, fixes.lla)

    angles = FrameAngles(t_ns=np.array([5, 6], np.int64), angle=np.array([0.1, 0.2]))
    js = frame_angles_to_msgs(angles, types=FAKE)
    assert js[0].position.typecode == "d"  # rclpy holds float64[] as array.array
    np.testing.assert_array_equal(frame_angles_from_msgs(js).angle, angles.angle)

    poses = _poses(3)
    np.testing.assert_array_equal(poses_from_odometry(odometry_msgs(poses, types=FAKE)).cov, poses.cov)
    np.testing.assert_array_equal(poses_from_path(path_msg(poses, types=FAKE)).p, poses.p)
    tf = tf_message([(1, "map", "imu", poses.p[0], poses.q[0])], types=FAKE)
    np.testing.assert_array_equal(poses_from_tf([tf], "map", "imu").p[0], poses.p[0])
    diag = diagnostic_array(1, [Diagnostic("a", 2, "m")], types=FAKE)
    assert diag.status[0].level == b"\x02"  # rclpy 'byte' is bytes
    assert diagnostics_from_msg(diag)[0].level == 2


def test_stamps_from_prefixes_mixed_endianness_and_ros1() -> None:
    from msg_adapters.raw import STAMP_PREFIX, stamps_from_prefixes

    t = np.array([0, 1, 1_700_000_000_999_999_999, 2**31 * 10**9 - 1], dtype=np.int64)
    samples = ImuSamples(t_ns=t, gyro=np.zeros((4, 3)), accel=np.zeros((4, 3)))
    raws = [cdr(m, "sensor_msgs/msg/Imu", little=k % 2 == 0) for k, m in enumerate(imu_to_msgs(samples))]
    np.testing.assert_array_equal(stamps_from_prefixes([r[:STAMP_PREFIX] for r in raws]), t)
    ros1 = [_ros1_imu(int(x), "imu", [0, 0, 0], [0, 0, 0], seq=7) for x in t]
    np.testing.assert_array_equal(stamps_from_prefixes([r[:STAMP_PREFIX] for r in ros1], "ros1"), t)
    with pytest.raises(ValueError, match="shorter"):
        stamps_from_prefixes([raws[0][:8]])
