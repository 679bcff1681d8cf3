"""Where message classes come from: the rosbags ROS 2 Jazzy typestore, or rclpy's generated classes.

Every builder in :mod:`msg_adapters` takes ``types=``, a mapping from a message type name
(``'sensor_msgs/msg/Imu'``) to its class.  The default is :func:`jazzy_types` (pure Python,
no ROS install needed, the classes ``rosbags`` serializes).  Nodes running under rclpy pass
:func:`rclpy_types`, a lazy resolver that imports ``sensor_msgs.msg`` etc. on first use.

The two families differ in how they hold sequences, which the builders hide through
:func:`is_rosbags_class`:

========================  =========================  ===============================
field kind                rosbags (dataclass)         rclpy (generated)
========================  =========================  ===============================
fixed array ``float64[9]``  numpy array               numpy array
``float64[]``             numpy array                 ``array.array('d')``
``uint8[]``               numpy array (uint8)         ``array.array('B')``
``byte``                  int                         ``bytes`` of length 1
========================  =========================  ===============================
"""
from __future__ import annotations

import array
import importlib
from collections.abc import Iterator, Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from kls_fusion.types import MessageError

MessageTypes = Mapping[str, Any]
"""A mapping from ROS message type name (``pkg/msg/Name``) to the message class."""


@lru_cache(maxsize=1)
def jazzy_typestore() -> Any:
    """The rosbags typestore of ROS 2 Jazzy (``Stores.ROS2_JAZZY``), created once."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def jazzy_types() -> MessageTypes:
    """Message type name -> rosbags dataclass of ROS 2 Jazzy (the builders' default)."""
    return jazzy_typestore().types  # type: ignore[no-any-return]


class _RclpyTypes(Mapping[str, Any]):
    """Lazy ``pkg/msg/Name`` -> ``importlib.import_module('pkg.msg').Name`` resolver."""

    def __init__(self) -> None:
        self._cache: dict[str, Any] = {}

    def __getitem__(self, name: str) -> Any:
        cls = self._cache.get(name)
        if cls is None:
            parts = name.split("/")
            if len(parts) != 3:
                raise KeyError(name)
            try:
                module = importlib.import_module(f"{parts[0]}.{parts[1]}")
                cls = getattr(module, parts[2])
            except (ImportError, AttributeError) as exc:
                raise KeyError(name) from exc
            self._cache[name] = cls
        return cls

    def __iter__(self) -> Iterator[str]:
        return iter(self._cache)

    def __len__(self) -> int:
        return len(self._cache)


_RCLPY_TYPES = _RclpyTypes()


def rclpy_types() -> MessageTypes:
    """Resolver for rclpy-generated classes (imports ``sensor_msgs.msg`` etc. lazily by name)."""
    return _RCLPY_TYPES


def resolve(types: MessageTypes | None, name: str) -> Any:
    """The class of message type ``name`` from ``types`` (default: Jazzy), or MessageError."""
    table = jazzy_types() if types is None else types
    try:
        return table[name]
    except KeyError:
        raise MessageError(f"message type {name!r} is not available in the given types mapping") from None


def is_rosbags_class(cls: Any) -> bool:
    """True for rosbags typestore dataclasses (they carry ``__msgtype__``), False for rclpy classes."""
    return hasattr(cls, "__msgtype__") and hasattr(cls, "__dataclass_fields__")


def float_seq(cls: Any, values: Any) -> Any:
    """An unbounded ``float64[]`` field value for messages of class ``cls``."""
    arr = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    if is_rosbags_class(cls):
        return arr
    out = array.array("d")
    out.frombytes(arr.tobytes())
    return out


def bytes_seq(cls: Any, data: Any) -> Any:
    """An unbounded ``uint8[]`` field value (e.g. PointCloud2.data) for messages of class ``cls``.

    rclpy: an ``array.array('B')`` filled by one memcpy (its setter's fast path; passing
    ``bytes`` makes rclpy iterate byte by byte).  rosbags: a uint8 numpy array.
    """
    view = memoryview(data).cast("B")
    if is_rosbags_class(cls):
        return np.frombuffer(view, dtype=np.uint8)
    out = array.array("B")
    out.frombytes(view)
    return out


def byte_value(cls: Any, value: int) -> Any:
    """A ``byte`` field value (e.g. DiagnosticStatus.level): int for rosbags, bytes for rclpy."""
    return int(value) if is_rosbags_class(cls) else bytes([int(value) & 0xFF])


def byte_to_int(value: Any) -> int:
    """Read a ``byte`` field from either family (int, or bytes of length 1)."""
    if isinstance(value, (bytes, bytearray)):
        return int(value[0]) if value else 0
    return int(value)
