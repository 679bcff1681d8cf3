"""Fast paths that read serialized messages without deserializing them one by one.

A 400 Hz IMU gives 1.4 million messages an hour; deserializing each costs ~15 us in
Python.  Messages of one topic nearly always share a byte layout (same frame_id, same
joint names), so here the layout is parsed once from a template message and every
message of the same length whose layout-defining bytes are identical is read through one
numpy structured dtype: one ``frombuffer`` per group instead of a Python loop.  Messages
that differ are parsed individually (still without the typestore), so the result is the
same as deserializing, only faster.

``fmt`` is ``'cdr'`` (ROS 2, either endianness, 4-byte encapsulation header, alignment
relative to the payload) or ``'ros1'`` (little endian, packed, header with ``seq``).
Header-only readers (:func:`header_stamp`, :func:`cloud_size`, :func:`navsat_status`)
serve ``kls-fusion info``.
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from kls_fusion.types import FrameAngles, ImuSamples, MessageError
from msg_adapters.common import SkippedMessage, where
from msg_adapters.imu import check_imu

_MAX_GROUPS = 16  # distinct layouts handled group-wise; beyond that, message by message
Buffer = bytes | bytearray | memoryview


class _Cursor:
    """Reads primitives from one serialized message, honouring CDR alignment."""

    def __init__(self, raw: Buffer, fmt: str) -> None:
        self.raw = raw
        self.fmt = fmt
        if fmt == "cdr":
            if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
                raise ValueError("not a plain CDR message (bad encapsulation header)")
            self.base = 4
            self.end = "<" if raw[1] == 1 else ">"
        elif fmt == "ros1":
            self.base = 0
            self.end = "<"
        else:
            raise ValueError(f"unknown raw format {fmt!r}")
        self.pos = self.base

    def align(self, n: int) -> None:
        if self.fmt == "cdr":
            self.pos += (-(self.pos - self.base)) % n

    def unpack(self, code: str) -> int | float:
        size = struct.calcsize(code)
        self.align(size)
        (value,) = struct.unpack_from(self.end + code, self.raw, self.pos)
        self.pos += size
        return value  # type: ignore[no-any-return]

    def string(self) -> str:
        """A length-prefixed string; in CDR the length counts a terminating NUL (the rules of rosbags)."""
        n = int(self.unpack("I"))
        if self.pos + n > len(self.raw):
            raise ValueError("string runs past the end of the message")
        data = bytes(self.raw[self.pos : self.pos + n])
        self.pos += n
        if self.fmt == "cdr":
            if n < 1 or not data.endswith(b"\x00"):
                raise ValueError(f"CDR string of length {n} without its terminating NUL")
            data = data[:-1]
        return data.decode("utf-8")

    def header(self) -> tuple[int, str, int]:
        """std_msgs/Header -> (stamp ns, frame_id, byte offset where the stamp's nanosec ends)."""
        if self.fmt == "ros1":
            self.unpack("I")  # seq
            sec = int(self.unpack("I"))
        else:
            sec = int(self.unpack("i"))
        nsec = int(self.unpack("I"))
        stamp_end = self.pos
        frame_id = self.string()
        return sec * 1_000_000_000 + nsec, frame_id, stamp_end


class _BadMessage(MessageError):
    """A malformed message; ``reason`` without the topic/index context."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(text)
        self.reason = reason


def _bad(topic: str, index: int, what: str, exc: Exception) -> MessageError:
    reason = f"cannot read serialized {what}: {exc}"
    return _BadMessage(f"{where(topic, index)}: {reason}", reason)


def stamp_or_none(raw: Buffer, fmt: str = "cdr") -> int | None:
    """The header stamp of a serialized message (for reports about a malformed one), None if too short."""
    try:
        return stamps_from_prefixes([bytes(raw[:STAMP_PREFIX])], fmt).tolist()[0]  # type: ignore[no-any-return]
    except (ValueError, IndexError):
        return None


def _skipper(raws: Sequence[Buffer], fmt: str, first_index: int,
             skipped: list[SkippedMessage] | None) -> Callable[[int, MessageError], None] | None:
    """The ``on_bad`` callback of :func:`_grouped` that records malformed messages (None = raise)."""
    if skipped is None:
        return None

    def on_bad(k: int, exc: MessageError) -> None:
        reason = getattr(exc, "reason", None) or str(exc)
        skipped.append(SkippedMessage(first_index + k, stamp_or_none(raws[k], fmt), reason))

    return on_bad


def header_stamp(raw: Buffer, fmt: str = "cdr") -> tuple[int, str]:
    """(stamp ns, frame_id) of a serialized message whose first field is std_msgs/Header."""
    t, frame, _ = _Cursor(raw, fmt).header()
    return t, frame


STAMP_PREFIX = 12  # bytes of a serialized message that hold its header stamp (CDR and ROS 1)


def stamps_from_prefixes(prefixes: Sequence[Buffer], fmt: str = "cdr") -> np.ndarray:
    """(n,) int64 header stamps from the first :data:`STAMP_PREFIX` bytes of n serialized messages.

    Vectorized (one ``frombuffer``): CDR rows may mix endiannesses; ROS 1 skips ``seq``.
    ValueError if a prefix is shorter than 12 bytes.
    """
    n = len(prefixes)
    if n == 0:
        return np.zeros(0, np.int64)
    buf = b"".join(prefixes)
    if len(buf) != n * STAMP_PREFIX:
        raise ValueError(f"a serialized message is shorter than its {STAMP_PREFIX}-byte header stamp")
    rows = np.frombuffer(buf, dtype=np.uint8).reshape(n, STAMP_PREFIX)
    if fmt == "ros1":
        sec = rows[:, 4:8].copy().view("<u4").reshape(-1).astype(np.int64)
        nsec = rows[:, 8:12].copy().view("<u4").reshape(-1).astype(np.int64)
    elif fmt == "cdr":
        body = rows[:, 4:12].copy()
        sec = body[:, 0:4].copy().view("<i4").reshape(-1).astype(np.int64)
        nsec = body[:, 4:8].copy().view("<u4").reshape(-1).astype(np.int64)
        big = rows[:, 1] == 0
        if big.any():
            sec[big] = body[big, 0:4].copy().view(">i4").reshape(-1)
            nsec[big] = body[big, 4:8].copy().view(">u4").reshape(-1)
    else:
        raise ValueError(f"unknown raw format {fmt!r}")
    return sec * 1_000_000_000 + nsec


def cloud_size(raw: Buffer, fmt: str = "cdr") -> tuple[int, int]:
    """(stamp ns, width*height) of a serialized PointCloud2, without touching its data."""
    cur = _Cursor(raw, fmt)
    t, _, _ = cur.header()
    height = int(cur.unpack("I"))
    width = int(cur.unpack("I"))
    return t, height * width


def navsat_status(raw: Buffer, fmt: str = "cdr") -> tuple[int, int]:
    """(stamp ns, status.status) of a serialized NavSatFix."""
    cur = _Cursor(raw, fmt)
    t, _, _ = cur.header()
    return t, int(cur.unpack("b"))


@dataclass(frozen=True)
class _Layout:
    """Where the values sit in one message layout; ``dtype=None``: message carries no value."""

    length: int
    sig: tuple[int, int]  # byte range that fixes the layout (must be equal within a group)
    dtype: np.dtype | None


def _grouped(
    raws: Sequence[Buffer],
    layout_of: Callable[[Buffer, int], _Layout],
    fmt: str,
    on_bad: Callable[[int, MessageError], None] | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray | None]]:
    """Yield (message indices, records) per layout group, covering every message once.

    A message whose layout cannot be read raises the MessageError of ``layout_of``, or, with
    ``on_bad``, is handed to ``on_bad(index, error)`` and left out."""
    n = len(raws)
    lens = np.fromiter(map(len, raws), dtype=np.int64, count=n)
    remaining = np.arange(n)
    groups = 0
    while remaining.size:
        k0 = int(remaining[0])
        try:
            lay = layout_of(raws[k0], k0)
        except MessageError as exc:
            if on_bad is None:
                raise
            on_bad(k0, exc)
            remaining = remaining[1:]
            continue
        if groups >= _MAX_GROUPS:
            cand = remaining[:1]
        else:
            cand = remaining[lens[remaining] == lay.length]
        groups += 1
        if cand.size == 1:
            rows = np.frombuffer(bytes(raws[k0]), dtype=np.uint8).reshape(1, -1)
        elif cand.size == n and cand[-1] == n - 1:
            rows = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(n, lay.length)
        else:
            rows = np.frombuffer(b"".join([raws[i] for i in cand.tolist()]), dtype=np.uint8).reshape(
                cand.size, lay.length
            )
        lo, hi = lay.sig
        same = (rows[:, lo:hi] == rows[0, lo:hi]).all(axis=1)
        if fmt == "cdr":
            same &= (rows[:, :2] == rows[0, :2]).all(axis=1)  # CDR encapsulation (endianness)
        idx = cand[same]
        if lay.dtype is None:
            yield idx, None
        else:
            sel = rows if same.all() else rows[same]
            yield idx, np.ascontiguousarray(sel).view(lay.dtype).reshape(-1)
        remaining = np.setdiff1d(remaining, idx, assume_unique=True)


def _max_tail(fmt: str) -> int:
    """Bytes a message may carry after its last field: CDR pads to 4 (as rosbags accepts), ROS 1 none."""
    return 3 if fmt == "cdr" else 0


def _stamp_dtype_fields(fmt: str, end: str) -> tuple[list[str], list[str], list[int]]:
    if fmt == "ros1":
        return ["sec", "nsec"], [end + "u4", end + "u4"], [4, 8]
    return ["sec", "nsec"], [end + "i4", end + "u4"], [4, 8]


def _records_to_ns(rec: np.ndarray) -> np.ndarray:
    return rec["sec"].astype(np.int64) * 1_000_000_000 + rec["nsec"].astype(np.int64)


def imu_from_raw(
    raws: Sequence[Buffer],
    *,
    fmt: str = "cdr",
    topic: str = "",
    first_index: int = 0,
    skipped: list[SkippedMessage] | None = None,
) -> ImuSamples:
    """Serialized sensor_msgs/Imu messages -> ImuSamples (same result as :func:`imu_from_msgs`).

    Strict by default: a malformed message or a non-finite reading raises MessageError naming
    topic, index and stamp.  With a ``skipped`` list (tolerant): malformed messages are left out
    and appended to it, non-finite readings are kept for the cleaning rules to drop and report
    (:func:`kls_fusion.io.input_checks.usable_imu`).
    """
    n = len(raws)
    if n == 0:
        return ImuSamples(t_ns=np.zeros(0, np.int64), gyro=np.zeros((0, 3)), accel=np.zeros((0, 3)))
    frame_ids: list[str] = []

    def layout_of(raw: Buffer, k: int) -> _Layout:
        try:
            cur = _Cursor(raw, fmt)
            _, frame, stamp_end = cur.header()
            cur.align(8)
            start = cur.pos
            if start + 37 * 8 > len(raw) or len(raw) - (start + 37 * 8) > _max_tail(fmt):
                raise ValueError(f"length {len(raw)} does not fit an Imu with frame_id {frame!r}")
        except (ValueError, struct.error) as exc:
            raise _bad(topic, first_index + k, "sensor_msgs/msg/Imu", exc) from None
        if not frame_ids:
            frame_ids.append(frame)
        names, formats, offsets = _stamp_dtype_fields(fmt, cur.end)
        dt = np.dtype(
            {
                "names": names + ["d"],
                "formats": formats + [(np.dtype(cur.end + "f8"), (37,))],
                "offsets": offsets + [start],
                "itemsize": len(raw),
            }
        )
        return _Layout(length=len(raw), sig=(stamp_end, start), dtype=dt)

    t_ns = np.empty(n, dtype=np.int64)
    gyro = np.empty((n, 3))
    accel = np.empty((n, 3))
    read = np.zeros(n, dtype=bool)
    for idx, rec in _grouped(raws, layout_of, fmt, _skipper(raws, fmt, first_index, skipped)):
        assert rec is not None
        t_ns[idx] = _records_to_ns(rec)
        d = rec["d"]
        gyro[idx] = d[:, 13:16]
        accel[idx] = d[:, 25:28]
        read[idx] = True
    samples = ImuSamples(t_ns=t_ns, gyro=gyro, accel=accel, frame_id=frame_ids[0] if frame_ids else "imu")
    if skipped is not None:
        return samples if read.all() else samples.select(read)
    return check_imu(samples, topic=topic, first_index=first_index)


def imu_from_cdr(data: Buffer) -> tuple[int, np.ndarray, np.ndarray]:
    """(stamp ns, gyro (3,), accel (3,)) of one serialized sensor_msgs/Imu (XCDR1, either endian).

    The single-message form of :func:`imu_from_raw` for a live subscription.  Layout after the
    4-byte encapsulation header: int32 sec, uint32 nanosec, string frame_id (uint32 length incl.
    NUL, bytes), padding to 8, then 37 float64: orientation (4), its covariance (9),
    angular_velocity (3), covariance (9), linear_acceleration (3), covariance (9).  ValueError
    (or struct.error) for a message that is not such an Imu.
    """
    buf = memoryview(data)
    if len(buf) < 16:
        raise ValueError(f"{len(buf)} bytes are too short for a serialized Imu")
    if buf[0] != 0 or buf[1] not in (0, 1):
        raise ValueError(f"encapsulation 0x{bytes(buf[:2]).hex()} is not XCDR1 (CDR_BE / CDR_LE)")
    end = "<" if buf[1] == 1 else ">"
    sec, nsec, n = struct.unpack_from(end + "iII", buf, 4)
    pos = 4 + ((12 + n + 7) & ~7)  # payload offset of the end of frame_id, aligned to 8
    if pos + 37 * 8 > len(buf):
        raise ValueError(f"length {len(buf)} does not fit an Imu with a {n}-byte frame_id")
    d = np.frombuffer(buf, dtype=np.dtype(end + "f8"), count=37, offset=pos)
    return sec * 1_000_000_000 + nsec, d[13:16].astype(float), d[25:28].astype(float)


def frame_angles_from_raw(
    raws: Sequence[Buffer],
    joint_name: str = "frame",
    *,
    fmt: str = "cdr",
    topic: str = "",
    first_index: int = 0,
    allow_missing: bool = False,
    skipped: list[SkippedMessage] | None = None,
) -> FrameAngles:
    """Serialized JointState messages -> FrameAngles of ``joint_name``.

    Same result and errors as :func:`msg_adapters.joint_state.frame_angles_from_msgs`:
    messages without the joint are skipped; MessageError if none names it (unless
    ``allow_missing``).  With a ``skipped`` list, malformed messages and non-finite positions
    are left out and appended to it instead of raising.
    """
    n = len(raws)
    if n == 0:
        return FrameAngles(t_ns=np.zeros(0, np.int64), angle=np.zeros(0))
    seen: set[str] = set()

    def layout_of(raw: Buffer, k: int) -> _Layout:
        try:
            cur = _Cursor(raw, fmt)
            t, _, stamp_end = cur.header()
            n_names = int(cur.unpack("I"))
            if cur.pos + 5 * n_names > len(raw):
                raise ValueError(f"{n_names} joint names cannot fit in {len(raw)} bytes")
            names = [cur.string() for _ in range(n_names)]
            seen.update(names)
            count = int(cur.unpack("I"))
            sig_end = cur.pos
            positions = 0
            for what in ("position", "velocity", "effort"):  # the whole message must hold together
                count_k = count if what == "position" else int(cur.unpack("I"))
                if count_k:
                    cur.align(8)  # CDR aligns the elements, an empty sequence has none
                if what == "position":
                    positions = cur.pos
                cur.pos += 8 * count_k
                if cur.pos > len(raw):
                    raise ValueError(f"{what} array of {count_k} runs past the end of the message")
            if len(raw) - cur.pos > _max_tail(fmt):
                raise ValueError(f"{len(raw) - cur.pos} bytes after the effort array")
            if joint_name not in names:
                return _Layout(length=len(raw), sig=(stamp_end, sig_end), dtype=None)
            col = names.index(joint_name)
            if count <= col:
                raise MessageError(
                    f"{where(topic, first_index + k, t)}: JointState names {joint_name!r} but has {count} positions"
                )
            offset = positions + 8 * col
        except (ValueError, struct.error) as exc:
            raise _bad(topic, first_index + k, "sensor_msgs/msg/JointState", exc) from None
        names_, formats, offsets = _stamp_dtype_fields(fmt, cur.end)
        dt = np.dtype(
            {
                "names": names_ + ["angle"],
                "formats": formats + [cur.end + "f8"],
                "offsets": offsets + [offset],
                "itemsize": len(raw),
            }
        )
        return _Layout(length=len(raw), sig=(stamp_end, sig_end), dtype=dt)

    t_ns = np.zeros(n, dtype=np.int64)
    angle = np.zeros(n)
    present = np.zeros(n, dtype=bool)
    for idx, rec in _grouped(raws, layout_of, fmt, _skipper(raws, fmt, first_index, skipped)):
        if rec is None:
            continue
        t_ns[idx] = _records_to_ns(rec)
        angle[idx] = rec["angle"]
        present[idx] = True
    if not present.any() and not allow_missing and not (skipped and len(skipped)):
        raise MessageError(
            f"{'topic ' + topic if topic else 'JointState messages'}: no message names joint "
            f"{joint_name!r} (names seen: {', '.join(sorted(seen)) or 'none'}); set topics.frame_joint_name"
        )
    ok = np.isfinite(angle) | ~present
    if not ok.all():
        bad = np.flatnonzero(~ok)
        if skipped is None:
            i = int(bad[0])
            raise MessageError(f"{where(topic, first_index + i, int(t_ns[i]))}: non-finite joint position")
        skipped.extend(SkippedMessage(first_index + i, int(t_ns[i]), f"non-finite joint position {angle[i]!r}")
                       for i in bad.tolist())
        skipped.sort(key=lambda s: s.index)
        present &= ok
    return FrameAngles(t_ns=t_ns[present], angle=angle[present])
