"""Vehicle motion constraint (``live.nhc_*``): a wheeled platform's point P does not slide.

Model (docs/live_engine.md, "Vehicle motion constraints"): the point P = ``live.nhc.point_base``
(base_link axes; the rear-axle centre of a car) moves along base x, so the y and z
components of its velocity in base axes are N(0, ``nhc_sigma_lateral_mps``^2) and
N(0, ``nhc_sigma_vertical_mps``^2).  With R_base_imu = Rz(encoder angle + offset), the imu
origin at l = ``extrinsics.l_base_imu`` (imu axes) from the base origin, omega the imu's rate
w.r.t. map (imu axes) and omega_b = R_base_imu omega - theta_dot e_z the base's:

    R_map_base^T v_P = R_base_imu R_map_imu^T v_imu + u,   u = omega_b x P - R_base_imu (omega x l)

(:func:`lever_velocity` is u); the factor is
:func:`~kls_fusion.live.factors.velocity_constraint_factor` on (X, V).  Applied at keyframes
with an encoder angle and a predicted speed of at least ``live.nhc.min_speed_mps``.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.live.factors import velocity_constraint_factor
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import ImuBuffer


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors (np.cross costs ~20 us on 3-vectors, this ~2 us)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def lever_velocity(R_base_imu: np.ndarray, omega_imu: np.ndarray, theta_dot: float, P_base: np.ndarray,
                   l_base_imu: np.ndarray) -> np.ndarray:
    """u (3,) m/s base axes: the velocity of the base point ``P_base`` (3,) m minus that of the
    imu origin, rotated into base axes.  ``omega_imu`` (3,) rad/s the imu's rate w.r.t. map in
    imu axes, ``theta_dot`` rad/s the head's rate about base z, ``l_base_imu`` (3,) m the imu
    origin from the base origin in imu axes."""
    omega_b = R_base_imu @ omega_imu
    omega_b[2] -= theta_dot  # base w.r.t. map, base axes
    u: np.ndarray = _cross3(omega_b, P_base) - R_base_imu @ _cross3(omega_imu, l_base_imu)
    return u


class VehicleConstraint:
    """The constraint's configuration and its factor at a keyframe, from the head angle
    track ``head`` and the gyro in ``buffer``."""

    def __init__(self, cfg: Config, head: HeadAngleTrack, buffer: ImuBuffer) -> None:
        self._head = head
        self._buffer = buffer
        live = cfg.live  # its keys are validated on config load (config._POSITIVE)
        self.sigmas = np.array([live.nhc.sigma_lateral_mps, live.nhc.sigma_vertical_mps], dtype=float)
        self.min_speed2 = float(live.nhc.min_speed_mps) ** 2
        self.point = np.asarray(live.nhc.point_base, dtype=float)
        self.l_base_imu = np.asarray(cfg.extrinsics.l_base_imu, dtype=float)

    def factor(self, kx: int, kv: int, t_ns: int, nav: Any, bias: Any, inv_scale: np.ndarray, w_ie: np.ndarray) -> Any:
        """The factor on keys (kx, kv) at physical t_ns for the predicted ``nav``
        (gtsam.NavState) and ``bias``; the gyro times ``inv_scale``, the Earth rate ``w_ie``
        (3,) map.  None when the encoder angle is unknown or the speed is below the gate."""
        v = nav.velocity()
        if float(v @ v) < self.min_speed2:
            return None
        enc = self._head.angle_rate_at(t_ns)
        if enc is None:
            return None
        ang, theta_dot = enc
        R_bi = self._head.R_base_imu(ang)
        g = self._buffer.raw_gyro_at(t_ns)
        if g is None:
            return None
        gyro = g * inv_scale  # at t_ns, linear
        R = nav.attitude().matrix()
        omega = gyro - bias.gyroscope() - R.T @ w_ie  # imu w.r.t. map, imu axes
        u = lever_velocity(R_bi, omega, theta_dot, self.point, self.l_base_imu)
        return velocity_constraint_factor((kx, kv), R_bi, u, (1, 2), self.sigmas)
