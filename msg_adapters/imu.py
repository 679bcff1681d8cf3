"""sensor_msgs/msg/Imu <-> :class:`ImuSamples` (REP-145: rad/s, specific force m/s^2, imu frame)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kls_fusion.types import ImuSamples, MessageError
from msg_adapters.common import first_bad_row, header_msg, stamps_ns, where
from msg_adapters.typesys import MessageTypes, resolve

IMU_TYPE = "sensor_msgs/msg/Imu"


def _vec3(msgs: Sequence[Any], attr: str) -> np.ndarray:
    rows = [(v.x, v.y, v.z) for v in (getattr(m, attr) for m in msgs)]
    return np.array(rows, dtype=np.float64).reshape(len(msgs), 3)


def check_imu(samples: ImuSamples, *, topic: str = "", first_index: int = 0) -> ImuSamples:
    """Raise MessageError naming topic, message index and stamp if any gyro/accel value is not finite."""
    ok = np.isfinite(samples.gyro).all(axis=1) & np.isfinite(samples.accel).all(axis=1)
    if not ok.all():
        i = first_bad_row(ok)
        raise MessageError(
            f"{where(topic, first_index + i, int(samples.t_ns[i]))}: non-finite IMU reading "
            f"angular_velocity={samples.gyro[i].tolist()} linear_acceleration={samples.accel[i].tolist()}"
        )
    return samples


def imu_from_msgs(msgs: Sequence[Any], *, topic: str = "", first_index: int = 0) -> ImuSamples:
    """Imu messages (rclpy or rosbags classes) -> ImuSamples, in message order.

    ``t_ns`` is the header stamp.  ``frame_id`` is taken from the first message.  NaN or inf
    in angular_velocity/linear_acceleration raises MessageError naming ``topic``, the message
    index (``first_index`` + position in ``msgs``, so chunked callers report the index in
    the topic) and the stamp.  Orientation and covariances are ignored.
    """
    samples = ImuSamples(
        t_ns=stamps_ns(msgs),
        gyro=_vec3(msgs, "angular_velocity"),
        accel=_vec3(msgs, "linear_acceleration"),
        frame_id=str(msgs[0].header.frame_id) if len(msgs) else "imu",
    )
    return check_imu(samples, topic=topic, first_index=first_index)


def imu_to_msgs(
    samples: ImuSamples,
    *,
    frame_id: str = "imu",
    types: MessageTypes | None = None,
    gyro_variance: float = 0.0,
    accel_variance: float = 0.0,
) -> list[Any]:
    """ImuSamples -> list of Imu messages.

    No orientation is provided: ``orientation_covariance[0] = -1`` as REP-145 prescribes.
    ``gyro_variance`` (rad^2/s^2) and ``accel_variance`` (m^2/s^4) fill the diagonal of the
    covariances; 0 means unknown.
    """
    imu_cls = resolve(types, IMU_TYPE)
    vec_cls = resolve(types, "geometry_msgs/msg/Vector3")
    quat_cls = resolve(types, "geometry_msgs/msg/Quaternion")
    cov_o = np.zeros(9)
    cov_o[0] = -1.0
    cov_g = np.diag([gyro_variance] * 3).reshape(9).astype(np.float64)
    cov_a = np.diag([accel_variance] * 3).reshape(9).astype(np.float64)
    gyro = samples.gyro.tolist()
    accel = samples.accel.tolist()
    out = []
    for k, t in enumerate(samples.t_ns.tolist()):
        g, a = gyro[k], accel[k]
        out.append(
            imu_cls(
                header=header_msg(t, frame_id, types),
                orientation=quat_cls(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=cov_o.copy(),
                angular_velocity=vec_cls(x=g[0], y=g[1], z=g[2]),
                angular_velocity_covariance=cov_g.copy(),
                linear_acceleration=vec_cls(x=a[0], y=a[1], z=a[2]),
                linear_acceleration_covariance=cov_a.copy(),
            )
        )
    return out
