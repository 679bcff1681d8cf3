"""The LAS scan angle of each point from the head and mirror angles.

LAS 1.4 defines the scan angle as the rotational position of the emitted pulse about the
along-track axis: 0 straight down, positive counter-clockwise looking forward from behind the
sensor (towards the right), +-180 deg up.  For a scanner on a rotating head the beam direction
in the platform's ``base`` frame (ROS axes: x forward, y left, z up) is

    d_base = Rz(theta(t) + encoder_offset) M_imu_scanner d_scanner

with theta the head's encoder angle at the point's time (interpolated, unwrapped) and
d_scanner the point's direction in the scanner frame (the mirror angle); without a head the
imu frame is the base frame.  The scan angle is ``atan2(-d_base_y, -d_base_z)``.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.types import FrameAngles


def head_angle_at(frame_angles: FrameAngles, t_ns: np.ndarray) -> np.ndarray:
    """(n,) rad: the encoder angle (unwrapped, linearly interpolated, held at the ends) at t_ns (n,) int64."""
    tf = np.asarray(frame_angles.t_ns, dtype=np.int64)
    ref = tf[0]
    ang = np.unwrap(np.asarray(frame_angles.angle, dtype=np.float64))
    out: np.ndarray = np.interp((np.asarray(t_ns, dtype=np.int64) - ref) * 1e-9, (tf - ref) * 1e-9, ang)
    return out


def scan_angle_deg(xyz_scanner: np.ndarray, M_imu_scanner: np.ndarray, head_angle: np.ndarray | None = None,
                   encoder_offset_rad: float = 0.0) -> np.ndarray:
    """(n,) LAS scan angle in degrees (-180..180) of points xyz_scanner (n, 3) m.

    M_imu_scanner (3, 3): the boresight; head_angle (n,) rad: the encoder angle at each point's
    time (None: no rotating head, the imu frame is the base frame)."""
    d = np.asarray(xyz_scanner, dtype=np.float64).reshape(-1, 3) @ np.asarray(M_imu_scanner, dtype=float).T
    if head_angle is not None:
        a = np.asarray(head_angle, dtype=np.float64) + encoder_offset_rad
        c, s = np.cos(a), np.sin(a)
        dx, dy = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
        d = np.stack([dx, dy, d[:, 2]], axis=1)
    out: np.ndarray = np.degrees(np.arctan2(-d[:, 1], -d[:, 2]))
    return out
