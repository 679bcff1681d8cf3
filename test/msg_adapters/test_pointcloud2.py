"""PointCloud2 decoding over random layouts (hypothesis), time conventions, writing, bad input.

The test packs every point with ``struct.pack_into`` at the offsets it chose, so the
expected values come from a code path independent of the decoder's structured dtype.
"""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.rclpy_standin import FakeRclpyTypes

from kls_fusion.errors import MessageError
from kls_fusion.types import Scan
from msg_adapters.pointcloud2 import (
    POINTFIELD_DTYPES,
    decode_cloud,
    scan_from_msg,
    scan_to_msg,
)
from msg_adapters.typesys import jazzy_typestore

TS = jazzy_typestore()
T = TS.types
STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
DATATYPE = {v: k for k, v in POINTFIELD_DTYPES.items()}
STAMP = 1_700_000_123_456_789_012


def make_cloud(
    layout: list[tuple[str, str, int]],
    values: dict[str, list[float | int]],
    *,
    width: int,
    height: int,
    point_pad: int,
    row_pad: int,
    big: bool,
    offsets: dict[str, int],
    stamp_ns: int = STAMP,
) -> object:
    """PointCloud2 (rosbags class) packing ``values[name][point]`` with struct at ``offsets``."""
    end = max((offsets[nm] + struct.calcsize(STRUCT[code]) * cnt for nm, code, cnt in layout), default=0)
    point_step = end + point_pad
    row_step = width * point_step + row_pad
    buf = bytearray(row_step * height)
    order = ">" if big else "<"
    for r in range(height):
        for c in range(width):
            k = r * width + c
            for nm, code, cnt in layout:
                struct.pack_into(order + STRUCT[code] * cnt, buf, r * row_step + c * point_step + offsets[nm],
                                 *([values[nm][k]] * cnt))
    fields = [T["sensor_msgs/msg/PointField"](name=nm, offset=offsets[nm], datatype=DATATYPE[code], count=cnt)
              for nm, code, cnt in layout]
    return T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id="scanner"),
        height=height, width=width, fields=fields, is_bigendian=big, point_step=point_step, row_step=row_step,
        data=np.frombuffer(bytes(buf), dtype=np.uint8), is_dense=False)


def _as(code: str, value: float) -> float | int:
    """``value`` as stored in a field of numpy type ``code`` (rounded to its precision)."""
    return np.array(value).astype(code).item() if code[0] == "f" else int(value)


@st.composite
def clouds(draw: st.DrawFn) -> tuple[object, dict]:
    width = draw(st.integers(0, 5))
    height = draw(st.integers(1, 3))
    n = width * height
    xyz_code = draw(st.sampled_from(["f4", "f8", "i2", "i4"]))
    layout: list[tuple[str, str, int]] = [(c, xyz_code, 1) for c in "xyz"]
    values: dict[str, list] = {}
    coord = st.floats(-1000, 1000, allow_nan=False) if xyz_code[0] == "f" else st.integers(-3000, 3000)
    for c in "xyz":
        values[c] = [_as(xyz_code, v) for v in draw(st.lists(coord, min_size=n, max_size=n))]
    nan_rows = set()
    if xyz_code[0] == "f" and n:
        nan_rows = set(draw(st.lists(st.integers(0, n - 1), max_size=n, unique=True)))
        for k in nan_rows:
            values[draw(st.sampled_from("xyz"))][k] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    iname = draw(st.sampled_from(["", "intensity", "reflectance"]))
    if iname:
        icode = draw(st.sampled_from(["f4", "u1", "u2", "f8"]))
        layout.append((iname, icode, 1))
        values[iname] = [_as(icode, v) for v in draw(st.lists(st.integers(0, 255), min_size=n, max_size=n))]
    convention = draw(st.sampled_from(["header", "relative_s", "relative_ns", "absolute_s"]))
    truth_off = draw(st.lists(st.integers(0, 100_000_000), min_size=n, max_size=n))  # ns after the stamp
    tname = ""
    if convention == "relative_s":
        tname = draw(st.sampled_from(["time", "t", "timestamp", "offset_time"]))
        tcode = draw(st.sampled_from(["f4", "f8"]))
        values[tname] = [_as(tcode, o * 1e-9) for o in truth_off]
    elif convention == "relative_ns":
        tname, tcode = draw(st.sampled_from(["t", "offset_time"])), "u4"
        values[tname] = list(truth_off)
    elif convention == "absolute_s":
        tname, tcode = draw(st.sampled_from(["timestamp", "t"])), "f8"
        values[tname] = [(STAMP + o) // 10**9 + ((STAMP + o) % 10**9) * 1e-9 for o in truth_off]
    if tname:
        layout.append((tname, tcode, 1))
    if draw(st.booleans()):
        layout.append(("ring", "u2", 1))
        values["ring"] = [7] * n
    if draw(st.booleans()):
        layout.append(("rgb_pad", "u1", 3))
        values["rgb_pad"] = [9] * n
    order = draw(st.permutations(layout))
    offsets, pos = {}, 0
    for nm, code, cnt in order:
        pos += draw(st.integers(0, 3))  # padding between fields, any alignment
        offsets[nm] = pos
        pos += struct.calcsize(STRUCT[code]) * cnt
    msg = make_cloud(order, values, width=width, height=height, point_pad=draw(st.integers(0, 8)),
                     row_pad=draw(st.integers(0, 9)), big=draw(st.booleans()), offsets=offsets)
    truth = dict(values=values, n=n, nan_rows=nan_rows, iname=iname, tname=tname, convention=convention,
                 truth_off=truth_off, tcode=tname and dict((a, b) for a, b, _ in layout)[tname])
    return msg, truth


def _check(scan: Scan, n_dropped: int, truth: dict) -> None:
    keep = [k for k in range(truth["n"]) if k not in truth["nan_rows"]]
    vals = truth["values"]
    assert n_dropped == len(truth["nan_rows"])
    np.testing.assert_array_equal(scan.xyz, np.array([[vals[c][k] for c in "xyz"] for k in keep]).reshape(-1, 3))
    if truth["iname"]:
        np.testing.assert_array_equal(scan.intensity, np.float32([vals[truth["iname"]][k] for k in keep]))
    else:
        assert not scan.intensity.any()
    assert scan.intensity.dtype == np.float32 and scan.t_ns.dtype == np.int64
    off = np.array([truth["truth_off"][k] for k in keep], dtype=np.int64)
    got = scan.t_ns - STAMP
    conv = truth["convention"]
    if conv == "header":
        assert not got.any()
    elif conv == "relative_ns":
        np.testing.assert_array_equal(got, off)
    elif conv == "relative_s":
        tol = 1 if truth["tcode"] == "f8" else off * 1.2e-7 + 1  # float32: 24-bit mantissa
        assert np.all(np.abs(got - off) <= tol)
    else:  # absolute float64 seconds resolve ~0.24 us at 1.7e9 s
        assert np.all(np.abs(got - off) <= 250)


@settings(max_examples=150, deadline=None)
@given(clouds())
def test_random_layouts_decode(case: tuple[object, dict]) -> None:
    msg, truth = case
    # through CDR serialization of the message itself as well
    msg2 = TS.deserialize_cdr(TS.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"), "sensor_msgs/msg/PointCloud2")
    for m in (msg, msg2):
        dec = decode_cloud(m)  # auto detection
        if truth["n"] or truth["convention"] == "header":
            expect = truth["convention"] if truth["n"] else dec.scan.time_source
            assert dec.scan.time_source == expect
        _check(dec.scan, dec.n_dropped, truth)
        assert dec.n_total == truth["n"] and dec.scan.stamp_ns == STAMP
        if truth["convention"] != "header":  # the explicit convention and field agree with auto
            explicit = decode_cloud(m, time_convention=truth["convention"], time_field=truth["tname"])
            _check(explicit.scan, explicit.n_dropped, truth)


@pytest.mark.parametrize("convention", ["relative_s", "relative_ns", "absolute_s", "header"])
@pytest.mark.parametrize("big", [False, True])
def test_scan_to_msg_roundtrip(convention: str, big: bool) -> None:
    rng = np.random.default_rng(2)
    n = 500
    t = STAMP + np.sort(rng.integers(0, 80_000_000, n))
    scan = Scan(t_ns=t, xyz=rng.normal(size=(n, 3)) * 50, intensity=rng.random(n).astype(np.float32), stamp_ns=STAMP)
    msg = scan_to_msg(scan, time_convention=convention, frame_id="vz", big_endian=big)
    raw = TS.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")
    back = scan_from_msg(TS.deserialize_cdr(raw, "sensor_msgs/msg/PointCloud2"))
    assert back.time_source == convention and back.frame_id == "vz"
    np.testing.assert_array_equal(back.xyz, scan.xyz.astype(np.float32))
    np.testing.assert_array_equal(back.intensity, scan.intensity)
    if convention in ("relative_s", "relative_ns"):
        np.testing.assert_array_equal(back.t_ns, t)  # float64 relative seconds keep every nanosecond
    elif convention == "absolute_s":
        assert np.abs(back.t_ns - t).max() <= 250
    else:
        assert np.all(back.t_ns == STAMP)


def test_relative_s_is_exact_over_a_long_scan() -> None:
    """float64 relative seconds: ns exact for offsets up to minutes (float32 would lose ~us)."""
    t = STAMP + np.array([0, 1, 999_999_999, 59_999_999_999, 299_999_999_997], dtype=np.int64)
    scan = Scan(t_ns=t, xyz=np.zeros((5, 3)), intensity=np.zeros(5, np.float32), stamp_ns=STAMP)
    np.testing.assert_array_equal(scan_from_msg(scan_to_msg(scan)).t_ns, t)


def test_relative_ns_out_of_range() -> None:
    scan = Scan(t_ns=np.array([STAMP - 1]), xyz=np.zeros((1, 3)), intensity=np.zeros(1, np.float32), stamp_ns=STAMP)
    with pytest.raises(MessageError, match="relative_ns"):
        scan_to_msg(scan, time_convention="relative_ns")


def test_rclpy_shaped_cloud() -> None:
    fake = FakeRclpyTypes()
    scan = Scan(t_ns=STAMP + np.arange(4) * 1000, xyz=np.arange(12.0).reshape(4, 3),
                intensity=np.ones(4, np.float32), stamp_ns=STAMP)
    msg = scan_to_msg(scan, types=fake)
    assert msg.data.typecode == "B"  # array.array, as rclpy holds uint8[]
    back = scan_from_msg(msg)
    np.testing.assert_array_equal(back.xyz, scan.xyz)
    np.testing.assert_array_equal(back.t_ns, scan.t_ns)


def _simple(**over: object) -> object:
    layout = [("x", "f4", 1), ("y", "f4", 1), ("z", "f4", 1), ("t", "u4", 1)]
    vals = {"x": [1.0, 2.0], "y": [0.0, 0.0], "z": [0.0, 0.0], "t": [0, 10]}
    msg = make_cloud(layout, vals, width=2, height=1, point_pad=0, row_pad=0, big=False,
                     offsets={"x": 0, "y": 4, "z": 8, "t": 12})
    for k, v in over.items():
        setattr(msg, k, v)
    return msg


CTX = r"/scanner/points, message 4 \(stamp 1700000123.456789012\)"


def test_bad_layouts_name_topic_index_stamp() -> None:
    msg = _simple(point_step=14)  # field t (4 bytes at 12) ends beyond point_step
    with pytest.raises(MessageError, match=CTX + ".*'t'.*beyond point_step 14"):
        scan_from_msg(msg, topic="/scanner/points", index=4)
    msg = _simple(data=_simple().data[:-3])
    with pytest.raises(MessageError, match=CTX + ".*29 bytes, expected.*32"):
        scan_from_msg(msg, topic="/scanner/points", index=4)
    msg = _simple(row_step=16)
    with pytest.raises(MessageError, match=CTX + ".*row_step 16 < width 2"):
        scan_from_msg(msg, topic="/scanner/points", index=4)
    bad_field = _simple()
    bad_field.fields[3].datatype = 9
    with pytest.raises(MessageError, match=CTX + ".*unknown datatype 9"):
        scan_from_msg(bad_field, topic="/scanner/points", index=4)
    no_z = _simple()
    no_z.fields = no_z.fields[:2] + no_z.fields[3:]
    with pytest.raises(MessageError, match=CTX + ".*lacks field.*z"):
        scan_from_msg(no_z, topic="/scanner/points", index=4)


def test_time_field_and_convention_overrides() -> None:
    msg = _simple()
    with pytest.raises(MessageError, match="time field 'stamp'.*fields: x, y, z, t"):
        scan_from_msg(msg, time_field="stamp", topic="/p")
    assert scan_from_msg(msg).time_source == "relative_ns"
    assert scan_from_msg(msg, time_convention="header").time_source == "header"
    # the same uint32 field declared to be relative seconds by the user: 10 s
    assert int(scan_from_msg(msg, time_convention="relative_s").t_ns[1] - STAMP) == 10 * 10**9
    no_time = _simple()
    no_time.fields = no_time.fields[:3]
    dec = decode_cloud(no_time)
    assert dec.scan.time_source == "header" and dec.time_field == ""
    with pytest.raises(MessageError, match="needs a time field"):
        scan_from_msg(no_time, time_convention="relative_ns")
    with pytest.raises(MessageError, match="not one of"):
        scan_from_msg(msg, time_convention="seconds")
