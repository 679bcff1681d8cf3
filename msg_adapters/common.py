"""Helpers shared by the adapters: stamps, headers, error context."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_adapters.typesys import MessageTypes, resolve


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (``sec``, ``nanosec``) -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamps_ns(msgs: Sequence[Any]) -> np.ndarray:
    """(n,) int64 header stamps of ``msgs`` (each with ``header.stamp.sec/nanosec``)."""
    n = len(msgs)
    sec = np.fromiter((m.header.stamp.sec for m in msgs), dtype=np.int64, count=n)
    nsec = np.fromiter((m.header.stamp.nanosec for m in msgs), dtype=np.int64, count=n)
    return sec * 1_000_000_000 + nsec


def split_ns(t_ns: int) -> tuple[int, int]:
    """int nanoseconds -> (sec, nanosec) with 0 <= nanosec < 1e9 (floor division, also for t < 0)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return sec, nsec


def time_msg(t_ns: int, types: MessageTypes | None = None) -> Any:
    """builtin_interfaces/msg/Time for ``t_ns``."""
    sec, nsec = split_ns(t_ns)
    return resolve(types, "builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)


def header_msg(t_ns: int, frame_id: str, types: MessageTypes | None = None) -> Any:
    """std_msgs/msg/Header with stamp ``t_ns`` and ``frame_id``."""
    return resolve(types, "std_msgs/msg/Header")(stamp=time_msg(t_ns, types), frame_id=str(frame_id))


def format_stamp(t_ns: int) -> str:
    """``'1700000000.123456789'`` for error messages (exact, no float rounding)."""
    sec, nsec = split_ns(t_ns)
    return f"{sec}.{nsec:09d}"


def where(topic: str, index: int, t_ns: int | None = None) -> str:
    """Error-message context: ``"topic /imu/data, message 12 (stamp 1700000000.000000000)"``."""
    name = f"topic {topic}" if topic else "message list"
    text = f"{name}, message {index}"
    if t_ns is not None:
        text += f" (stamp {format_stamp(t_ns)})"
    return text


def first_bad_row(ok: np.ndarray) -> int:
    """Index of the first False in a boolean (n,) array (caller checks that one exists)."""
    return int(np.flatnonzero(~ok)[0])


@dataclass(frozen=True)
class SkippedMessage:
    """A message a tolerant decoder left out: its index in the topic, its header stamp (None if
    unreadable) and why."""

    index: int
    t_ns: int | None
    reason: str
