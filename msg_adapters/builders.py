"""Builders for the live outputs: Odometry, PoseStamped, Path, TFMessage, DiagnosticArray.

Poses are numpy: position ``p`` (3,) metres of ``child`` in ``frame``, quaternion ``q``
(4,) Hamilton **x, y, z, w** rotating child -> frame.  Covariances are ROS order
(x, y, z, rotX, rotY, rotZ), 6x6, about the fixed axes of ``frame`` for the pose; the
twist of an Odometry is expressed in the child frame (REP-105).  Every builder takes
``types`` (default: rosbags Jazzy classes; pass :func:`msg_adapters.typesys.rclpy_types`
under rclpy).  The inverse conversions live in :mod:`msg_adapters.poses`.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.types import MessageError, PoseSamples
from msg_adapters.common import header_msg
from msg_adapters.typesys import MessageTypes, byte_value, resolve

DIAGNOSTIC_LEVELS = {"OK": 0, "WARN": 1, "ERROR": 2, "STALE": 3}


def _vec(values: Any, n: int, what: str) -> list[float]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise MessageError(f"{what}: expected {n} numbers, got shape {np.shape(values)}")
    return arr.tolist()


def _cov36(cov: Any, what: str) -> np.ndarray:
    if cov is None:
        return np.zeros(36)
    arr = np.asarray(cov, dtype=np.float64)
    if arr.size != 36:
        raise MessageError(f"{what}: expected a 6x6 covariance, got shape {arr.shape}")
    return arr.reshape(36).copy()


def pose_msg(p: Any, q: Any, types: MessageTypes | None = None) -> Any:
    """geometry_msgs/msg/Pose from p (3,) and q (4,) xyzw."""
    x, y, z = _vec(p, 3, "position")
    qx, qy, qz, qw = _vec(q, 4, "quaternion")
    return resolve(types, "geometry_msgs/msg/Pose")(
        position=resolve(types, "geometry_msgs/msg/Point")(x=x, y=y, z=z),
        orientation=resolve(types, "geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
    )


def pose_stamped_msg(
    t_ns: int, p: Any, q: Any, *, frame_id: str = "map", types: MessageTypes | None = None
) -> Any:
    """geometry_msgs/msg/PoseStamped."""
    return resolve(types, "geometry_msgs/msg/PoseStamped")(
        header=header_msg(t_ns, frame_id, types), pose=pose_msg(p, q, types)
    )


def odometry_msg(
    t_ns: int,
    p: Any,
    q: Any,
    *,
    frame_id: str = "map",
    child_frame_id: str = "imu",
    pose_cov: Any = None,
    v: Any = None,
    w: Any = None,
    twist_cov: Any = None,
    types: MessageTypes | None = None,
) -> Any:
    """nav_msgs/msg/Odometry: pose of ``child_frame_id`` in ``frame_id``.

    pose_cov: (6, 6) ROS order about the map axes; v (3,) m/s and w (3,) rad/s: twist in
    the child frame; twist_cov (6, 6).  Missing parts are zeros.
    """
    vec = resolve(types, "geometry_msgs/msg/Vector3")
    vx, vy, vz = _vec(np.zeros(3) if v is None else v, 3, "linear velocity")
    wx, wy, wz = _vec(np.zeros(3) if w is None else w, 3, "angular velocity")
    return resolve(types, "nav_msgs/msg/Odometry")(
        header=header_msg(t_ns, frame_id, types),
        child_frame_id=str(child_frame_id),
        pose=resolve(types, "geometry_msgs/msg/PoseWithCovariance")(
            pose=pose_msg(p, q, types), covariance=_cov36(pose_cov, "pose_cov")
        ),
        twist=resolve(types, "geometry_msgs/msg/TwistWithCovariance")(
            twist=resolve(types, "geometry_msgs/msg/Twist")(
                linear=vec(x=vx, y=vy, z=vz), angular=vec(x=wx, y=wy, z=wz)
            ),
            covariance=_cov36(twist_cov, "twist_cov"),
        ),
    )


def odometry_msgs(poses: PoseSamples, *, types: MessageTypes | None = None) -> list[Any]:
    """One Odometry per sample of ``poses`` (frame/child from the container, cov if present)."""
    cov = poses.cov
    return [
        odometry_msg(
            t, poses.p[k], poses.q[k], frame_id=poses.frame, child_frame_id=poses.child,
            pose_cov=None if cov is None else cov[k], types=types,
        )
        for k, t in enumerate(poses.t_ns.tolist())
    ]


def path_msg(
    poses: PoseSamples,
    *,
    stamp_ns: int | None = None,
    decimation: int = 1,
    types: MessageTypes | None = None,
) -> Any:
    """nav_msgs/msg/Path of every ``decimation``-th sample (the last one always included).

    Header stamp: ``stamp_ns`` or the last sample's time; frame: ``poses.frame``.
    """
    n = len(poses)
    step = max(int(decimation), 1)
    idx = list(range(0, n, step))
    if n and idx[-1] != n - 1:
        idx.append(n - 1)
    stamp = int(stamp_ns) if stamp_ns is not None else (int(poses.t_ns[-1]) if n else 0)
    return resolve(types, "nav_msgs/msg/Path")(
        header=header_msg(stamp, poses.frame, types),
        poses=[pose_stamped_msg(int(poses.t_ns[k]), poses.p[k], poses.q[k], frame_id=poses.frame, types=types)
               for k in idx],
    )


def transform_stamped_msg(
    t_ns: int, parent: str, child: str, p: Any, q: Any, *, types: MessageTypes | None = None
) -> Any:
    """geometry_msgs/msg/TransformStamped: ``child`` in ``parent`` (p (3,), q (4,) xyzw)."""
    x, y, z = _vec(p, 3, "translation")
    qx, qy, qz, qw = _vec(q, 4, "rotation")
    return resolve(types, "geometry_msgs/msg/TransformStamped")(
        header=header_msg(t_ns, parent, types),
        child_frame_id=str(child),
        transform=resolve(types, "geometry_msgs/msg/Transform")(
            translation=resolve(types, "geometry_msgs/msg/Vector3")(x=x, y=y, z=z),
            rotation=resolve(types, "geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
        ),
    )


def tf_message(
    transforms: Sequence[tuple[int, str, str, Any, Any]], *, types: MessageTypes | None = None
) -> Any:
    """tf2_msgs/msg/TFMessage from ``[(t_ns, parent, child, p, q), ...]``."""
    return resolve(types, "tf2_msgs/msg/TFMessage")(
        transforms=[transform_stamped_msg(t, a, b, p, q, types=types) for t, a, b, p, q in transforms]
    )


@dataclass(frozen=True)
class Diagnostic:
    """One diagnostic_msgs/DiagnosticStatus: level 0 OK, 1 WARN, 2 ERROR, 3 STALE."""

    name: str
    level: int = 0
    message: str = ""
    hardware_id: str = ""
    values: Mapping[str, Any] = field(default_factory=dict)


def _level(level: Any) -> int:
    if isinstance(level, str):
        if level.upper() not in DIAGNOSTIC_LEVELS:
            raise MessageError(f"diagnostic level {level!r} is not one of {', '.join(DIAGNOSTIC_LEVELS)}")
        return DIAGNOSTIC_LEVELS[level.upper()]
    value = int(level)
    if value not in DIAGNOSTIC_LEVELS.values():
        raise MessageError(f"diagnostic level {value} is not 0..3")
    return value


def diagnostic_array(
    t_ns: int,
    statuses: Sequence[Diagnostic | Mapping[str, Any]],
    *,
    types: MessageTypes | None = None,
) -> Any:
    """diagnostic_msgs/msg/DiagnosticArray; statuses as :class:`Diagnostic` or dicts of its fields.

    ``level`` may be 0..3 or 'OK'/'WARN'/'ERROR'/'STALE'; ``values`` are written as strings
    (floats with repr precision).
    """
    status_cls = resolve(types, "diagnostic_msgs/msg/DiagnosticStatus")
    kv_cls = resolve(types, "diagnostic_msgs/msg/KeyValue")
    out = []
    for s in statuses:
        d = s if isinstance(s, Diagnostic) else Diagnostic(**dict(s))
        out.append(
            status_cls(
                level=byte_value(status_cls, _level(d.level)),
                name=str(d.name),
                message=str(d.message),
                hardware_id=str(d.hardware_id),
                values=[kv_cls(key=str(k), value=str(v)) for k, v in d.values.items()],
            )
        )
    return resolve(types, "diagnostic_msgs/msg/DiagnosticArray")(header=header_msg(t_ns, "", types), status=out)
