"""Corrupted messages at random (hypothesis): a clear error (KlsError) or the right result, never a crash.

The oracle for serialized messages is rosbags' own CDR deserializer: when a decoder here
returns values, rosbags must read the same bytes to the same values; when rosbags cannot
read them, the decoders must refuse them (strict) or leave them out and say so (tolerant).
PointCloud2 fields are checked against a per-point ``struct.unpack`` of the data buffer.
"""
from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from kls_fusion.errors import KlsError
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples
from msg_adapters.common import SkippedMessage
from msg_adapters.imu import imu_from_msgs, imu_to_msgs
from msg_adapters.joint_state import frame_angles_from_msgs, frame_angles_to_msgs
from msg_adapters.navsatfix import gnss_from_msgs, gnss_to_msgs
from msg_adapters.pointcloud2 import POINTFIELD_DTYPES, decode_cloud
from msg_adapters.raw import frame_angles_from_raw, imu_from_raw
from msg_adapters.typesys import jazzy_typestore

TS = jazzy_typestore()
T = TS.types
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
T0 = 1_700_000_000_000_000_000
ANY_FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1e308, -1e-308]))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(a, float), np.asarray(b, float), equal_nan=True))


def _oracle(raw: bytes, msgtype: str) -> Any:
    """The rosbags reading of ``raw``, or None when rosbags cannot read it."""
    try:
        return TS.deserialize_cdr(raw, msgtype)
    except Exception:  # rosbags raises many kinds on bad bytes: that is the oracle's "no"
        return None


@st.composite
def corrupted(draw: st.DrawFn, raw: bytes) -> bytes:
    """``raw`` with one of: truncation, random bytes overwritten, bytes inserted, a length field made huge."""
    kind = draw(st.sampled_from(["truncate", "overwrite", "insert", "huge_length", "encapsulation", "none"]))
    b = bytearray(raw)
    if kind == "truncate":
        return bytes(b[: draw(st.integers(0, max(len(b) - 1, 0)))])
    if kind == "overwrite":
        for _ in range(draw(st.integers(1, 8))):
            b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
        return bytes(b)
    if kind == "insert":
        at = draw(st.integers(0, len(b)))
        return bytes(b[:at] + draw(st.binary(min_size=1, max_size=16)) + b[at:])
    if kind == "huge_length":  # the frame_id length (CDR offset 12) or any aligned uint32
        at = draw(st.sampled_from([12] + list(range(12, max(len(b) - 4, 13), 4))))
        struct.pack_into("<I", b, at, draw(st.sampled_from([2**31, 2**32 - 1, len(b), len(b) + 1])))
        return bytes(b)
    if kind == "encapsulation":
        b[0], b[1] = draw(st.integers(0, 255)), draw(st.integers(0, 255))
        return bytes(b)
    return bytes(b)


# ------------------------------------------------------------------ Imu


def _imu_raw(t_ns: int, frame: str, gyro: list[float], accel: list[float]) -> bytes:
    s = ImuSamples(t_ns=np.array([t_ns], np.int64), gyro=np.array([gyro]), accel=np.array([accel]))
    return bytes(TS.serialize_cdr(imu_to_msgs(s, frame_id=frame)[0], "sensor_msgs/msg/Imu"))


@st.composite
def imu_bytes(draw: st.DrawFn) -> tuple[bytes, bytes]:
    raw = _imu_raw(T0 + draw(st.integers(0, 10**12)), draw(st.text(max_size=9)),
                   [draw(ANY_FLOAT) for _ in range(3)], [draw(ANY_FLOAT) for _ in range(3)])
    return raw, draw(corrupted(raw))


@FUZZ
@given(imu_bytes())
def test_corrupted_imu_bytes_give_a_clear_error_or_the_right_samples(case: tuple[bytes, bytes]) -> None:
    _, bad = case
    ref = _oracle(bad, "sensor_msgs/msg/Imu")
    try:
        out = imu_from_raw([bad], topic="/imu")
    except KlsError as exc:
        assert "/imu" in str(exc)
    else:
        assert ref is not None, "decoded bytes that rosbags cannot read"
        g = [ref.angular_velocity.x, ref.angular_velocity.y, ref.angular_velocity.z]
        a = [ref.linear_acceleration.x, ref.linear_acceleration.y, ref.linear_acceleration.z]
        assert _same(out.gyro[0], g) and _same(out.accel[0], a)
        assert int(out.t_ns[0]) == ref.header.stamp.sec * 10**9 + ref.header.stamp.nanosec
        assert np.isfinite(out.gyro).all() and np.isfinite(out.accel).all()  # strict: finite or refused
    skipped: list[SkippedMessage] = []
    good = _imu_raw(T0, "imu", [0.1, 0.2, 0.3], [0.0, 0.0, 9.8])
    tol = imu_from_raw([good, bad, good], topic="/imu", skipped=skipped)  # tolerant: never raises
    assert len(tol) + len(skipped) == 3 and [s.index for s in skipped] in ([], [1])
    assert _same(tol.gyro[0], [0.1, 0.2, 0.3]) and _same(tol.gyro[-1], [0.1, 0.2, 0.3])
    if not skipped:
        assert ref is not None
        assert _same(tol.gyro[1], [ref.angular_velocity.x, ref.angular_velocity.y, ref.angular_velocity.z])


@FUZZ
@given(st.lists(st.tuples(ANY_FLOAT, ANY_FLOAT, ANY_FLOAT), min_size=1, max_size=6))
def test_decoded_imu_fields_with_nan_inf_are_refused_naming_the_message(rows: list[tuple[float, ...]]) -> None:
    n = len(rows)
    s = ImuSamples(t_ns=T0 + np.arange(n, dtype=np.int64), gyro=np.array(rows), accel=np.zeros((n, 3)))
    msgs = imu_to_msgs(s)
    finite = np.isfinite(s.gyro).all(axis=1)
    try:
        out = imu_from_msgs(msgs, topic="/imu")
    except KlsError as exc:
        assert not finite.all() and f"message {int(np.flatnonzero(~finite)[0])}" in str(exc)
    else:
        assert finite.all() and _same(out.gyro, s.gyro)


# ------------------------------------------------------------------ NavSatFix


@st.composite
def fixes(draw: st.DrawFn) -> GnssFixes:
    n = draw(st.integers(1, 6))
    coord = st.one_of(st.floats(-80, 80), st.sampled_from([math.nan, math.inf, -math.inf]))
    lla = np.array([[draw(coord), draw(coord), draw(coord)] for _ in range(n)])
    cov = np.array([[draw(st.one_of(st.floats(0, 10), st.just(math.nan))) for _ in range(9)] for _ in range(n)])
    return GnssFixes(t_ns=T0 + np.arange(n, dtype=np.int64) * 142_857_143, lla=lla, cov=cov.reshape(n, 3, 3),
                     status=np.array([draw(st.integers(-2, 2)) for _ in range(n)], np.int8),
                     cov_type=np.array([draw(st.integers(0, 3)) for _ in range(n)], np.int8))


@FUZZ
@given(fixes())
def test_navsatfix_fields_strict_refuses_tolerant_drops_exactly_the_bad_fixes(f: GnssFixes) -> None:
    msgs = gnss_to_msgs(f)
    fix = f.status >= 0
    bad = fix & ~np.isfinite(f.lla).all(axis=1)
    bad |= fix & ~np.isfinite(f.cov).all(axis=(1, 2)) & (f.cov_type != 0)
    try:
        out = gnss_from_msgs(msgs, topic="/fix")
    except KlsError as exc:
        assert any(f"message {i} " in str(exc) for i in np.flatnonzero(bad).tolist()), str(exc)
    else:
        assert not bad.any() and _same(out.lla, f.lla)
    skipped: list[SkippedMessage] = []
    tol = gnss_from_msgs(msgs, topic="/fix", skipped=skipped)
    assert [s.index for s in skipped] == np.flatnonzero(bad).tolist()
    assert all(s.t_ns == int(f.t_ns[s.index]) for s in skipped)
    keep = ~bad
    np.testing.assert_array_equal(tol.t_ns, f.t_ns[keep])
    assert _same(tol.lla, f.lla[keep]) and tol.status.tolist() == f.status[keep].tolist()
    assert np.isfinite(tol.cov).all()


@FUZZ
@given(st.data())
def test_corrupted_navsatfix_bytes_decode_to_what_they_say_or_are_left_out(data: st.DataObject) -> None:
    f = GnssFixes(t_ns=np.array([T0], np.int64), lla=np.array([[48.1, 11.5, 520.0]]),
                  cov=np.eye(3)[None] * 1e-4, status=np.array([2], np.int8), cov_type=np.array([2], np.int8))
    raw = bytes(TS.serialize_cdr(gnss_to_msgs(f)[0], "sensor_msgs/msg/NavSatFix"))
    bad = data.draw(corrupted(raw))
    msg = _oracle(bad, "sensor_msgs/msg/NavSatFix")
    if msg is None:
        return  # the bag reader turns this into a BagError (tolerant: a left-out message)
    skipped: list[SkippedMessage] = []
    out = gnss_from_msgs([msg], topic="/fix", skipped=skipped)
    assert len(out) + len(skipped) == 1
    if len(out):
        assert _same(out.lla[0], [msg.latitude, msg.longitude, msg.altitude])
        assert out.status[0] == msg.status.status and (out.status[0] < 0 or np.isfinite(out.lla).all())


# ------------------------------------------------------------------ JointState


@st.composite
def joint_bytes(draw: st.DrawFn) -> tuple[bytes, float]:
    angle = draw(ANY_FLOAT)
    fa = FrameAngles(t_ns=np.array([T0], np.int64), angle=np.array([angle]))
    msg = frame_angles_to_msgs(fa, joint_name=draw(st.sampled_from(["frame", "frame2", ""])))[0]
    if draw(st.booleans()):
        msg.name = [draw(st.text(max_size=5)) for _ in range(draw(st.integers(0, 3)))] + list(msg.name)
        positions = np.concatenate([np.zeros(len(msg.name) - 1), msg.position])
        msg.position = positions[: draw(st.integers(0, len(msg.name)))]
    raw = bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    return draw(corrupted(raw)), angle


@FUZZ
@given(joint_bytes())
def test_corrupted_joint_state_bytes_give_a_clear_error_or_the_right_angle(case: tuple[bytes, float]) -> None:
    bad, _ = case
    ref = _oracle(bad, "sensor_msgs/msg/JointState")
    try:
        out = frame_angles_from_raw([bad], "frame", topic="/enc", allow_missing=True)
    except KlsError as exc:
        assert "/enc" in str(exc) or "JointState" in str(exc)
    else:
        assert ref is not None, "decoded bytes that rosbags cannot read"
        expect = frame_angles_from_msgs([ref], "frame", topic="/enc", allow_missing=True)
        assert _same(out.angle, expect.angle) and np.array_equal(out.t_ns, expect.t_ns)
    skipped: list[SkippedMessage] = []
    tol = frame_angles_from_raw([bad], "frame", topic="/enc", allow_missing=True, skipped=skipped)
    assert np.isfinite(tol.angle).all() and len(tol) <= 1


# ------------------------------------------------------------------ PointCloud2

CODES = {v: k for k, v in POINTFIELD_DTYPES.items()}
STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def reference_xyz(msg: Any) -> tuple[np.ndarray, int] | None:
    """Per-point struct.unpack of x, y, z (first definition of each name), finite rows only; None when
    the layout does not hold the points (the decoder must refuse it)."""
    fields = {}
    for f in msg.fields:
        fields.setdefault(f.name, f)
    if any(c not in fields for c in "xyz"):
        return None
    n = msg.width * msg.height
    if msg.point_step >= 2**31 or min(msg.point_step, msg.row_step, msg.width, msg.height) < 0:
        return None  # no numpy item size, or a negative size: refused whatever the point count
    data = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes())
    short_rows = msg.row_step < msg.width * msg.point_step
    if n and (msg.point_step <= 0 or short_rows or len(data) != msg.row_step * msg.height):
        return None
    for f in msg.fields:  # every field must be valid, a repeated name too (the first definition is used)
        code = POINTFIELD_DTYPES.get(f.datatype)
        if code is None or f.offset < 0 or f.offset + np.dtype(code).itemsize * max(f.count, 1) > msg.point_step:
            return None
    if n == 0:  # no point whatever the rows say (a height of 2**31 with a width of 0 holds nothing)
        return np.zeros((0, 3)), 0
    order = ">" if msg.is_bigendian else "<"
    rows = []
    for r in range(msg.height):
        for c in range(msg.width):
            base = r * msg.row_step + c * msg.point_step
            rows.append([struct.unpack_from(order + STRUCT[POINTFIELD_DTYPES[fields[k].datatype]], data,
                                            base + fields[k].offset)[0] for k in "xyz"])
    xyz = np.array(rows, dtype=np.float64).reshape(n, 3)
    keep = np.isfinite(xyz).all(axis=1)
    return xyz[keep], int(n - keep.sum())


@st.composite
def bad_clouds(draw: st.DrawFn) -> Any:
    width, height = draw(st.integers(0, 4)), draw(st.integers(0, 3))
    codes = ["f4", "f8", "i2", "u1", "i4"]
    layout = []
    offset = 0
    for name in draw(st.permutations(["x", "y", "z", "intensity"])):
        code = draw(st.sampled_from(codes))
        layout.append([name, offset, CODES[code], 1])
        offset += np.dtype(code).itemsize
    point_step = offset + draw(st.integers(0, 4))
    row_step = width * point_step + draw(st.integers(0, 5))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    values = rng.normal(size=row_step * height * 2).astype(np.float32)
    values[rng.random(values.size) < 0.05] = np.nan
    data = values.view(np.uint8)[: row_step * height].copy()
    # corruptions of the decoded fields
    for _ in range(draw(st.integers(0, 3))):
        what = draw(st.sampled_from(["offset", "datatype", "count", "point_step", "row_step", "width", "height",
                                     "truncate", "drop_field", "duplicate_field"]))
        if what == "offset" and layout:
            draw(st.sampled_from(layout))[1] = draw(st.sampled_from([0, 1, 3, point_step - 1, point_step, 2**31]))
        elif what == "datatype" and layout:
            draw(st.sampled_from(layout))[2] = draw(st.sampled_from([0, 9, 255, 7, 8]))
        elif what == "count" and layout:
            draw(st.sampled_from(layout))[3] = draw(st.sampled_from([0, 2, 3, 2**31, 2**32 - 1]))
        elif what == "point_step":
            point_step = draw(st.sampled_from([0, 1, point_step + 1, 2**31]))
        elif what == "row_step":
            row_step = draw(st.sampled_from([0, row_step - 1, row_step + 7, 2**32 - 1]))
        elif what == "width":
            width = draw(st.sampled_from([0, width + 1, 2**31]))
        elif what == "height":
            height = draw(st.sampled_from([0, height + 1, 2**31]))
        elif what == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
        elif what == "drop_field" and layout:
            layout.remove(draw(st.sampled_from(layout)))
        elif what == "duplicate_field" and layout:
            layout.append(list(draw(st.sampled_from(layout))))
    field_cls = T["sensor_msgs/msg/PointField"]
    fields = [field_cls(name=nm, offset=off, datatype=dt, count=cnt) for nm, off, dt, cnt in layout]
    return T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=5),
                                        frame_id="scanner"),
        height=height, width=width, fields=fields, is_bigendian=draw(st.booleans()), point_step=point_step,
        row_step=row_step, data=data, is_dense=False)


@FUZZ
@given(bad_clouds())
def test_corrupted_cloud_fields_give_a_clear_error_or_exactly_the_points_of_the_buffer(msg: Any) -> None:
    ref = reference_xyz(msg)
    try:
        dec = decode_cloud(msg, time_convention="header", topic="/pts", index=4)
    except KlsError as exc:
        assert ref is None and "/pts, message 4" in str(exc)
        return
    assert ref is not None, "decoded a cloud whose layout does not hold its points"
    xyz, dropped = ref
    assert dec.n_dropped == dropped
    np.testing.assert_array_equal(dec.scan.xyz, xyz)
    assert (dec.scan.t_ns == 1_700_000_000_000_000_005).all()


@FUZZ
@given(st.data())
def test_corrupted_cloud_bytes_deserialize_to_a_cloud_that_decodes_right_or_is_refused(data: st.DataObject) -> None:
    msg = data.draw(bad_clouds())
    try:
        raw = bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    except struct.error:  # a size beyond uint32 (or negative) cannot be serialized at all
        assume(False)
    back = _oracle(data.draw(corrupted(raw)), "sensor_msgs/msg/PointCloud2")
    if back is None:
        return  # a BagError at deserialization: ScanIterator leaves the message out
    ref = reference_xyz(back)
    try:
        dec = decode_cloud(back, time_convention="header", topic="/pts")
    except KlsError:
        assert ref is None
        return
    assert ref is not None
    np.testing.assert_array_equal(dec.scan.xyz, ref[0])


@FUZZ
@given(st.lists(st.one_of(st.floats(-2.0, 2.0), st.sampled_from([math.nan, math.inf, 1e300, -1e12, 3e9])),
                min_size=1, max_size=8))
def test_point_times_out_of_range_are_dropped_not_wrapped(times: list[float]) -> None:
    n = len(times)
    pts = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("time", "<f8")])
    pts["x"] = np.arange(n) + 1.0
    pts["time"] = times
    from msg_adapters.pointcloud2 import cloud_msg

    msg = cloud_msg(pts, stamp_ns=T0, frame_id="s")
    dec = decode_cloud(msg, time_convention="relative_s")
    t = np.array(times)
    ok = np.isfinite(t) & (np.abs(t) <= 1e9)
    np.testing.assert_array_equal(dec.scan.xyz[:, 0], pts["x"][ok])
    np.testing.assert_array_equal(dec.scan.t_ns, T0 + np.rint(t[ok] * 1e9).astype(np.int64))
    assert dec.n_dropped == int((~ok).sum())
