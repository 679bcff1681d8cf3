"""Typed numpy containers that carry sensor data between layers (the data contract).

Every container holds int64 nanosecond stamps ``t_ns`` (ROS time, i.e. the message
header stamp or the per-point absolute time) and float64 arrays.  Containers are
plain frozen dataclasses: no ROS, no I/O.  ``concat`` joins containers of one kind,
``select`` takes a boolean mask or index array over the first axis.

The ROS adapters (:mod:`msg_adapters`) depend on this module and on nothing else of the core: it
also re-exports :class:`~kls_fusion.errors.MessageError`, the error an adapter raises for a
malformed message.  :class:`Check` is the record of one quality finding, which every layer reports.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import numpy as np

from kls_fusion.errors import MessageError

__all__ = ["FAIL", "PASS", "STATUS_RANK", "WARN", "Check", "Container", "FrameAngles", "GnssFixes", "ImuSamples", "MessageError", "PoseSamples",
           "Scan"]

T = TypeVar("T", bound="Container")


class Container:
    """Shared helpers: length, masking, concatenation and a shape check."""

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])  # type: ignore[attr-defined]

    def select(self: T, index: Any) -> T:
        """Rows ``index`` (bool mask or integer array) of every per-row array."""
        n = len(self)
        kwargs = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n:
                kwargs[f.name] = value[index]
            else:
                kwargs[f.name] = value
        return type(self)(**kwargs)

    @classmethod
    def concat(cls: type[T], parts: list[T]) -> T:
        """Join containers of one kind along the first axis (per-row arrays only)."""
        if not parts:
            raise ValueError(f"{cls.__name__}.concat needs at least one part")
        first = parts[0]
        n0 = len(first)
        kwargs = {}
        for f in fields(first):  # type: ignore[arg-type]
            value = getattr(first, f.name)
            if isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n0:
                kwargs[f.name] = np.concatenate([getattr(p, f.name) for p in parts], axis=0)
            else:
                kwargs[f.name] = value
        return cls(**kwargs)

    def _check(self, **shapes: tuple[int, ...]) -> None:
        n = len(self)
        if self.t_ns.dtype != np.int64:  # type: ignore[attr-defined]
            raise TypeError(f"{type(self).__name__}.t_ns must be int64 nanoseconds")
        for name, tail in shapes.items():
            arr = getattr(self, name)
            if arr.shape != (n, *tail):
                raise ValueError(
                    f"{type(self).__name__}.{name} has shape {arr.shape}, expected {(n, *tail)}"
                )


@dataclass(frozen=True, eq=False)
class ImuSamples(Container):
    """IMU samples, REP-145: ``gyro`` rad/s and ``accel`` specific force m/s^2 in the imu frame.

    t_ns: (n,) int64 stamps; gyro, accel: (n, 3) float64.
    """

    t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    frame_id: str = "imu"

    def __post_init__(self) -> None:
        self._check(gyro=(3,), accel=(3,))


@dataclass(frozen=True, eq=False)
class GnssFixes(Container):
    """GNSS fixes (sensor_msgs/NavSatFix).

    t_ns: (n,) int64; lla: (n, 3) latitude deg, longitude deg, ellipsoidal height m;
    cov: (n, 3, 3) ENU covariance m^2; cov_type: (n,) int8 NavSatFix position_covariance_type;
    status: (n,) int8 NavSatStatus.status (-1 no fix, 0 fix, 1 SBAS, 2 GBAS/RTK).
    """

    t_ns: np.ndarray
    lla: np.ndarray
    cov: np.ndarray
    status: np.ndarray
    cov_type: np.ndarray
    frame_id: str = "gnss"

    def __post_init__(self) -> None:
        self._check(lla=(3,), cov=(3, 3), status=(), cov_type=())


@dataclass(frozen=True, eq=False)
class FrameAngles(Container):
    """Encoder angle of the rotating head relative to the base (rad, about the base z axis).

    t_ns: (n,) int64; angle: (n,) float64 as published (may wrap at +-pi).
    """

    t_ns: np.ndarray
    angle: np.ndarray

    def __post_init__(self) -> None:
        self._check(angle=())


@dataclass(frozen=True, eq=False)
class Scan(Container):
    """Points of one or more PointCloud2 messages in the scanner frame.

    t_ns: (n,) int64 absolute per-point acquisition time (header stamp plus offset);
    xyz: (n, 3) float64 metres in ``scanner``; intensity: (n,) float32;
    stamp_ns: int64 header stamp of the (first) message;
    time_source: how per-point time was obtained ("relative_s", "relative_ns",
    "absolute_s", or "header" when the cloud had no time field).
    """

    t_ns: np.ndarray
    xyz: np.ndarray
    intensity: np.ndarray
    stamp_ns: int = 0
    time_source: str = "relative_s"
    frame_id: str = "scanner"

    def __post_init__(self) -> None:
        self._check(xyz=(3,), intensity=())


@dataclass(frozen=True, eq=False)
class PoseSamples(Container):
    """Sampled trajectory: pose of ``child`` (imu) in ``frame`` (map).

    t_ns: (n,) int64; p: (n, 3) float64 position m; q: (n, 4) unit quaternion
    Hamilton (x, y, z, w) rotating child -> frame.  ``cov`` optional (n, 6, 6)
    in ROS order (x, y, z, rotX, rotY, rotZ) about fixed (frame) axes.
    """

    t_ns: np.ndarray
    p: np.ndarray
    q: np.ndarray
    cov: np.ndarray | None = None
    frame: str = "map"
    child: str = "imu"

    def __post_init__(self) -> None:
        self._check(p=(3,), q=(4,))
        if self.cov is not None:
            self._check(cov=(6, 6))


# --- quality findings: every layer reports its checks in this record (kls_fusion.evaluation.quality folds them)

PASS, WARN, FAIL = "pass", "warn", "fail"
STATUS_RANK = {PASS: 0, WARN: 1, FAIL: 2}


@dataclass(frozen=True)
class Check:
    """One quality finding.

    name: dotted identifier, step first (``"kalman.gnss_rejections"``); status: pass | warn | fail;
    reason: a sentence a surveyor can act on, with the numbers and the limit it was judged by;
    value / limit: the measured figure and the threshold (optional, for tables and tests).
    """

    name: str
    status: str
    reason: str
    value: float | None = None
    limit: float | None = None

    def __post_init__(self) -> None:
        if self.status not in STATUS_RANK:
            raise ValueError(f"check {self.name}: status must be pass, warn or fail, got {self.status!r}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"check": self.name, "status": self.status, "reason": self.reason}
        if self.value is not None:
            out["value"] = float(self.value)
        if self.limit is not None:
            out["limit"] = float(self.limit)
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Check:
        return cls(str(d["check"]), str(d["status"]), str(d["reason"]), d.get("value"), d.get("limit"))
