"""sensor_msgs/msg/PointCloud2 <-> :class:`Scan`, vectorized over the byte buffer.

Decoding builds one numpy structured dtype from the message's ``fields`` (offsets,
``point_step`` as item size, byte order from ``is_bigendian``) and views ``data`` through
it with strides ``(row_step, point_step)``, so any field order, per-point padding, row
padding, ``height > 1`` and both endiannesses are read without copying the buffer; only
the x, y, z, intensity and time columns are converted.  Points with a non-finite x, y, z
(or time) are dropped and counted (``is_dense: false`` clouds).

Per-point time (DESIGN.md), ``time_convention``:

``relative_s``   float seconds relative to the header stamp (``time``, ``t``, ``timestamp``, ``offset_time``)
``relative_ns``  integer nanoseconds relative to the header stamp (uint32 ``t``, ``offset_time``)
``absolute_s``   float64 seconds since the epoch (``timestamp``, ``t``)
``header``       ignore any time field: every point gets the header stamp
``auto``         the first present field of ``time, t, timestamp, offset_time`` (or ``time_field``);
                 integer datatype -> ``relative_ns``; float with values above 1e9 ->
                 ``absolute_s``; other float -> ``relative_s``; no time field -> ``header``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.types import MessageError, Scan
from msg_adapters.common import header_msg, stamp_to_ns, where
from msg_adapters.typesys import MessageTypes, bytes_seq, is_rosbags_class, resolve

POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"

#: sensor_msgs/PointField datatype -> numpy type code (byte order added per message)
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
POINTFIELD_NAMES: dict[int, str] = {
    1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32", 7: "FLOAT32", 8: "FLOAT64",
}
_DATATYPE_OF_CODE = {v: k for k, v in POINTFIELD_DTYPES.items()}

TIME_FIELDS = ("time", "t", "timestamp", "offset_time")
INTENSITY_FIELDS = ("intensity", "reflectance")
TIME_CONVENTIONS = ("auto", "relative_s", "relative_ns", "absolute_s", "header")
_XYZ = "__kls_xyz__"  # name of the synthetic (3,) field viewing adjacent x, y, z at once
ABSOLUTE_THRESHOLD_S = 1.0e9  # float time values above this are absolute Unix seconds (after 2001-09-09)

#: field written by :func:`scan_to_msg` per convention: (name, numpy code)
WRITE_TIME_FIELD = {"relative_s": ("time", "f8"), "relative_ns": ("t", "u4"), "absolute_s": ("timestamp", "f8")}


@dataclass(frozen=True)
class FieldInfo:
    """One PointField: byte ``offset`` in the point, numpy type code, element ``count``."""

    name: str
    offset: int
    code: str
    count: int


@dataclass(frozen=True)
class DecodedCloud:
    """Result of :func:`decode_cloud`.

    scan: the finite points; n_total: width*height; n_dropped: points removed for a
    non-finite x/y/z/time; time_field: the field used for per-point time ('' if none);
    fields: every field of the message by name.
    """

    scan: Scan
    n_total: int
    n_dropped: int
    time_field: str
    fields: dict[str, FieldInfo]


def _context(msg: Any, topic: str, index: int) -> str:
    try:
        t = stamp_to_ns(msg.header.stamp)
    except AttributeError:
        t = None
    return where(topic, index, t)


def cloud_fields(msg: Any, *, topic: str = "", index: int = 0) -> dict[str, FieldInfo]:
    """Validate the layout of a PointCloud2 and return its fields by name.

    MessageError (naming topic, message index, stamp) for an unknown datatype, a field that
    ends beyond ``point_step``, ``row_step < width * point_step`` or a data length other than
    ``row_step * height``.
    """
    point_step = int(msg.point_step)
    row_step = int(msg.row_step)
    width, height = int(msg.width), int(msg.height)
    if min(point_step, row_step, width, height) < 0 or point_step >= 2**31:
        raise MessageError(
            f"{_context(msg, topic, index)}: PointCloud2 with impossible sizes (width {width}, height {height}, "
            f"point_step {point_step}, row_step {row_step})"
        )
    out: dict[str, FieldInfo] = {}
    for f in msg.fields:
        name, offset, datatype, count = str(f.name), int(f.offset), int(f.datatype), max(int(f.count), 1)
        if offset < 0:
            raise MessageError(f"{_context(msg, topic, index)}: PointCloud2 field {name!r} has offset {offset}")
        code = POINTFIELD_DTYPES.get(datatype)
        if code is None:
            raise MessageError(
                f"{_context(msg, topic, index)}: PointCloud2 field {name!r} has unknown datatype {datatype}"
            )
        end = offset + np.dtype(code).itemsize * count
        if end > point_step:
            raise MessageError(
                f"{_context(msg, topic, index)}: PointCloud2 field {name!r} ({POINTFIELD_NAMES[datatype]} x{count} "
                f"at offset {offset}) ends at byte {end}, beyond point_step {point_step}"
            )
        if name not in out:  # first definition wins, as in sensor_msgs_py
            out[name] = FieldInfo(name, offset, code, count)
    n = width * height
    if n and point_step <= 0:
        raise MessageError(f"{_context(msg, topic, index)}: PointCloud2 with {n} points has point_step 0")
    if n and row_step < width * point_step:
        raise MessageError(
            f"{_context(msg, topic, index)}: PointCloud2 row_step {row_step} < width {width} x point_step {point_step}"
        )
    size = len(memoryview(msg.data).cast("B")) if not isinstance(msg.data, list) else len(msg.data)
    if n and size != row_step * height:
        raise MessageError(
            f"{_context(msg, topic, index)}: PointCloud2 data has {size} bytes, expected row_step {row_step} x "
            f"height {height} = {row_step * height} (width {width}, point_step {point_step})"
        )
    return out


def _buffer(data: Any) -> Any:
    if isinstance(data, np.ndarray):
        return data
    if isinstance(data, list):  # plain Python lists (hand-built messages)
        return np.asarray(data, dtype=np.uint8)
    return memoryview(data).cast("B")


def _view(msg: Any, fields: dict[str, FieldInfo], names: list[str]) -> np.ndarray:
    """(height, width) structured view over ``msg.data`` (no copy) holding the requested ``names``."""
    order = ">" if bool(msg.is_bigendian) else "<"
    formats = []
    for nm in names:
        info = fields[nm]
        base = np.dtype(order + info.code)
        formats.append((base, (info.count,)) if info.count > 1 else base)
    dt = np.dtype(
        {
            "names": names,
            "formats": formats,
            "offsets": [fields[nm].offset for nm in names],
            "itemsize": int(msg.point_step),
        }
    )
    height, width = int(msg.height), int(msg.width)
    if height * width == 0:
        return np.zeros((0, 0), dtype=dt)
    return np.ndarray(
        shape=(height, width),
        dtype=dt,
        buffer=_buffer(msg.data),
        offset=0,
        strides=(int(msg.row_step), int(msg.point_step)),
    )


def _column(view: np.ndarray, name: str) -> np.ndarray:
    """(height*width,) first element of field ``name`` (a copy only when rows are padded)."""
    col = view[name]
    if col.ndim == 3:  # count > 1: (height, width, count)
        col = col[:, :, 0]
    return col.reshape(-1)


def detect_time_convention(info: FieldInfo, values: np.ndarray) -> str:
    """``auto`` rule: integer -> relative_ns; float above 1e9 -> absolute_s; else relative_s."""
    if np.dtype(info.code).kind in "iu":
        return "relative_ns"
    sample = values[:: max(1, values.size // 4096)]  # a cloud is either all absolute or all relative
    finite = sample[np.isfinite(sample)]
    if finite.size and float(np.abs(finite).max()) > ABSOLUTE_THRESHOLD_S:
        return "absolute_s"
    return "relative_s"


# |time| above these cannot be a point time (and would overflow int64 ns): such points are dropped
MAX_TIME = {"absolute_s": 9.0e9, "relative_s": 1.0e9, "relative_ns": 1.0e18}


def usable_times(values: np.ndarray, convention: str) -> np.ndarray:
    """(n,) bool: time values that are finite and within :data:`MAX_TIME` of ``convention``."""
    if values.dtype.kind in "iu":
        return np.ones(values.shape, dtype=bool)
    limit = MAX_TIME.get(convention, MAX_TIME["relative_s"])
    with np.errstate(invalid="ignore"):
        return np.abs(values.astype(np.float64)) <= limit  # False for NaN


def point_times_ns(values: np.ndarray, convention: str, stamp_ns: int) -> np.ndarray:
    """Per-point int64 ns from a time column in ``convention`` (non-finite or out-of-range values
    (:func:`usable_times`) give 0; mask them)."""
    if convention == "relative_ns" and values.dtype.kind in "iu":
        out = values.astype(np.int64)
        out += np.int64(stamp_ns)
        return out
    v = values.astype(np.float64)  # a fresh copy, modified in place below
    finite = usable_times(v, convention)
    if not finite.all():
        v[~finite] = 0.0
    if convention == "relative_ns":
        np.rint(v, out=v)
    elif convention == "relative_s":
        v *= 1e9
        np.rint(v, out=v)
    elif convention == "absolute_s":
        whole = np.floor(v)  # the fraction v - floor(v) is exact in float64
        v -= whole
        v *= 1e9
        np.rint(v, out=v)
        out = whole.astype(np.int64)
        out *= np.int64(1_000_000_000)
        out += v.astype(np.int64)
        return out
    else:
        raise ValueError(f"unknown time convention {convention!r}")
    out = v.astype(np.int64)
    out += np.int64(stamp_ns)
    return out


def decode_cloud(
    msg: Any,
    *,
    time_convention: str = "auto",
    time_field: str = "",
    topic: str = "",
    index: int = 0,
) -> DecodedCloud:
    """PointCloud2 (rclpy or rosbags class) -> :class:`DecodedCloud` (see the module doc).

    ``time_field`` names the per-point time field explicitly ('' = first of TIME_FIELDS).
    An explicit ``time_convention`` other than ``auto``/``header`` requires a time field.
    Missing x/y/z, a named ``time_field`` that is absent, or a bad layout raise MessageError
    naming ``topic``, the message ``index`` and its stamp.
    """
    if time_convention not in TIME_CONVENTIONS:
        raise MessageError(
            f"{_context(msg, topic, index)}: time convention {time_convention!r} is not one of "
            f"{', '.join(TIME_CONVENTIONS)}"
        )
    fields = cloud_fields(msg, topic=topic, index=index)
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise MessageError(
            f"{_context(msg, topic, index)}: PointCloud2 lacks field(s) {', '.join(missing)} "
            f"(fields: {', '.join(fields) or 'none'})"
        )
    stamp_ns = stamp_to_ns(msg.header.stamp)
    tname = ""
    if time_field:
        if time_field not in fields:
            raise MessageError(
                f"{_context(msg, topic, index)}: time field {time_field!r} (lidar.point_time.field_name) not in the cloud "
                f"(fields: {', '.join(fields)})"
            )
        tname = time_field
    elif time_convention != "header":
        tname = next((nm for nm in TIME_FIELDS if nm in fields), "")
        if not tname and time_convention != "auto":
            raise MessageError(
                f"{_context(msg, topic, index)}: time convention {time_convention!r} needs a time field "
                f"({', '.join(TIME_FIELDS)}) but the cloud has {', '.join(fields)}; set lidar.point_time.field_name"
            )
    if time_convention == "header":
        tname = ""
    iname = next((nm for nm in INTENSITY_FIELDS if nm in fields), "")

    fx, fy, fz = fields["x"], fields["y"], fields["z"]
    size = np.dtype(fx.code).itemsize
    packed = (  # the usual layout: x, y, z adjacent and of one type -> one (3,) subarray field
        fx.code == fy.code == fz.code and fy.offset == fx.offset + size and fz.offset == fx.offset + 2 * size
    )
    if packed:
        fields_v = {**fields, _XYZ: FieldInfo(_XYZ, fx.offset, fx.code, 3)}
        names = [_XYZ] + [nm for nm in (iname, tname) if nm and nm not in ("x", "y", "z")]
    else:
        fields_v = fields
        names = ["x", "y", "z"] + [nm for nm in (iname, tname) if nm and nm not in ("x", "y", "z")]
    view = _view(msg, fields_v, list(dict.fromkeys(names)))
    n_total = int(view.size)
    if packed:
        xyz = view[_XYZ].reshape(n_total, 3).astype(np.float64)
    else:
        xyz = np.empty((n_total, 3), dtype=np.float64)
        xyz[:, 0] = _column(view, "x")
        xyz[:, 1] = _column(view, "y")
        xyz[:, 2] = _column(view, "z")
    fin = np.isfinite(xyz)
    keep = fin[:, 0] & fin[:, 1] & fin[:, 2]  # (much faster than .all(axis=1))

    if tname:
        tvals = _column(view, tname)
        conv = time_convention if time_convention != "auto" else detect_time_convention(fields[tname], tvals)
        if tvals.dtype.kind == "f":
            keep &= usable_times(tvals, conv)
        t_ns = point_times_ns(tvals, conv, stamp_ns)
    else:
        conv = "header"
        t_ns = np.full(n_total, stamp_ns, dtype=np.int64)
    with np.errstate(over="ignore"):  # a float64 intensity beyond float32 becomes inf
        intensity = _column(view, iname).astype(np.float32) if iname else np.zeros(n_total, dtype=np.float32)
    n_keep = int(np.count_nonzero(keep))
    if n_keep != n_total:
        xyz, intensity, t_ns = xyz[keep], intensity[keep], t_ns[keep]
    scan = Scan(
        t_ns=t_ns,
        xyz=xyz,
        intensity=intensity,
        stamp_ns=stamp_ns,
        time_source=conv,
        frame_id=str(msg.header.frame_id),
    )
    return DecodedCloud(scan=scan, n_total=n_total, n_dropped=n_total - n_keep, time_field=tname, fields=fields)


def scan_from_msg(
    msg: Any,
    *,
    time_convention: str = "auto",
    time_field: str = "",
    topic: str = "",
    index: int = 0,
) -> Scan:
    """PointCloud2 -> Scan (finite points only); :func:`decode_cloud` also reports the drop count."""
    return decode_cloud(msg, time_convention=time_convention, time_field=time_field, topic=topic, index=index).scan


def point_fields_msgs(layout: list[tuple[str, int, str, int]], types: MessageTypes | None = None) -> list[Any]:
    """PointField messages for ``[(name, offset, numpy code, count), ...]``."""
    cls = resolve(types, "sensor_msgs/msg/PointField")
    return [
        cls(name=nm, offset=int(off), datatype=_DATATYPE_OF_CODE[code], count=int(cnt)) for nm, off, code, cnt in layout
    ]


def cloud_msg(
    points: np.ndarray,
    *,
    stamp_ns: int,
    frame_id: str,
    types: MessageTypes | None = None,
    height: int = 1,
    is_dense: bool = True,
) -> Any:
    """PointCloud2 from a structured array (its field offsets, item size and byte order).

    ``points`` (n,) structured with fields of PointField types (scalars or 1-D subarrays)
    and one byte order; ``height`` must divide n (rows without padding).
    """
    dt = points.dtype
    if dt.names is None:
        raise MessageError("cloud_msg needs a structured array")
    n = int(points.shape[0])
    if height < 1 or n % height:
        raise MessageError(f"cloud_msg: height {height} does not divide {n} points")
    layout = []
    big = None
    fields = dt.fields
    assert fields is not None  # a structured dtype (names checked above)
    for nm in dt.names:
        fdt, off = fields[nm][0], fields[nm][1]
        base, count = (fdt.subdtype[0], int(np.prod(fdt.subdtype[1]))) if fdt.subdtype else (fdt, 1)
        code = base.kind + str(base.itemsize)
        if code not in _DATATYPE_OF_CODE:
            raise MessageError(f"cloud_msg: field {nm!r} has dtype {base} that PointField cannot express")
        if base.itemsize > 1:
            fb = base.byteorder == ">" or (base.byteorder == "=" and sys.byteorder == "big")
            if big is not None and fb != big:
                raise MessageError("cloud_msg: fields have mixed byte orders")
            big = fb
        layout.append((nm, int(off), code, count))
    cls = resolve(types, POINTCLOUD2_TYPE)
    width = n // height
    data = np.ascontiguousarray(points).view(np.uint8).reshape(-1)
    kwargs = dict(
        header=header_msg(stamp_ns, frame_id, types),
        height=int(height) if n else 1,
        width=int(width),
        fields=point_fields_msgs(layout, types),
        is_bigendian=bool(big),
        point_step=int(dt.itemsize),
        row_step=int(dt.itemsize * width),
        is_dense=bool(is_dense),
    )
    if is_rosbags_class(cls):
        return cls(data=bytes_seq(cls, data), **kwargs)
    msg = cls(**kwargs)
    msg.data = bytes_seq(cls, data)  # setter fast path (array.array 'B'), see rosidl_python#156
    return msg


def scan_to_msg(
    scan: Scan,
    *,
    time_convention: str = "relative_s",
    frame_id: str = "scanner",
    types: MessageTypes | None = None,
    stamp_ns: int | None = None,
    big_endian: bool = False,
) -> Any:
    """Scan -> PointCloud2 with x, y, z float32 (m), intensity float32 and a time field.

    Time per ``time_convention``: ``relative_s`` float64 ``time`` (s after the header stamp;
    float64 so that nanoseconds survive), ``relative_ns`` uint32 ``t`` (must lie in
    [0, 4.29 s) after the stamp), ``absolute_s`` float64 ``timestamp`` (Unix s, ~0.24 us
    resolution), ``header`` no time field.  The header stamp is ``stamp_ns`` or
    ``scan.stamp_ns``.  Casting xyz to float32 is lossless only near the origin: centring
    on a local origin is the caller's business.
    """
    if time_convention not in WRITE_TIME_FIELD and time_convention != "header":
        raise MessageError(f"scan_to_msg: cannot write time convention {time_convention!r}")
    stamp = int(scan.stamp_ns if stamp_ns is None else stamp_ns)
    o = ">" if big_endian else "<"
    names, formats, offsets = ["x", "y", "z", "intensity"], [o + "f4"] * 4, [0, 4, 8, 12]
    if time_convention in WRITE_TIME_FIELD:
        tname, tcode = WRITE_TIME_FIELD[time_convention]
        names.append(tname)
        formats.append(o + tcode)
        offsets.append(16)
    itemsize = 24 if len(names) == 5 and formats[-1].endswith("f8") else (20 if len(names) == 5 else 16)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize})
    n = len(scan)
    pts = np.zeros(n, dtype=dt)
    pts["x"], pts["y"], pts["z"] = scan.xyz[:, 0], scan.xyz[:, 1], scan.xyz[:, 2]
    pts["intensity"] = scan.intensity
    rel = scan.t_ns - np.int64(stamp)
    if time_convention == "relative_s":
        pts["time"] = rel.astype(np.float64) * 1e-9
    elif time_convention == "relative_ns":
        if n and (int(rel.min()) < 0 or int(rel.max()) >= 2**32):
            raise MessageError(
                f"scan_to_msg: relative_ns needs point times within [0, 4.29 s) of the header stamp "
                f"{stamp}, got offsets {int(rel.min())}..{int(rel.max())} ns"
            )
        pts["t"] = rel.astype(np.uint32)
    elif time_convention == "absolute_s":
        sec, nsec = np.divmod(scan.t_ns, np.int64(1_000_000_000))
        pts["timestamp"] = sec.astype(np.float64) + nsec.astype(np.float64) * 1e-9
    return cloud_msg(
        pts,
        stamp_ns=stamp,
        frame_id=frame_id,
        types=types,
        is_dense=bool(np.isfinite(scan.xyz).all()),
    )
