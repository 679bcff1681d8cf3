"""The vehicle motion constraint alone: its lever terms against rigid-body kinematics, and its
factor's error equal to the true side slip of the base point on a known motion."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import config_from_dict
from kls_fusion.geometry import so3
from kls_fusion.geometry.head import rz
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import ImuBuffer
from kls_fusion.live.vehicle_constraint import VehicleConstraint, lever_velocity

NS = 1_000_000_000
P_BASE = np.array([0.6, 0.0, -1.75])  # the car's rear axle from the head's axis, base axes
L_BASE_IMU = np.array([0.04, -0.01, 0.2])


def _motion(t: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """(p_map_base, R_map_base, head angle, R_map_imu, p_map_imu) of a car that yaws, rolls
    and pitches, with the head turning at ~150 deg/s."""
    R_mb = so3.exp(np.array([0.05 * np.sin(1.1 * t), 0.03 * np.cos(2.0 * t), 0.9 * t]))
    p_b = np.array([8.0 * t, 2.0 * np.sin(t), 0.1 * t])
    theta = 2.6 * t + 0.3 * np.sin(3.0 * t)
    R_mi = R_mb @ rz(np.array(theta))
    return p_b, R_mb, theta, R_mi, p_b + R_mi @ L_BASE_IMU


def _rates(t: float, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """(v_imu map, v_P map, theta_dot, omega imu w.r.t. map in imu axes) by central differences."""
    a, b = _motion(t - h), _motion(t + h)
    v_imu = (b[4] - a[4]) / (2 * h)
    v_P = ((b[0] + b[1] @ P_BASE) - (a[0] + a[1] @ P_BASE)) / (2 * h)
    omega = so3.log(a[3].T @ b[3]) / (2 * h)
    return v_imu, v_P, (b[2] - a[2]) / (2 * h), omega


@pytest.mark.parametrize("t", [0.3, 1.7, 4.2])
def test_lever_terms_are_rigid_body_kinematics(t: float) -> None:
    """R_map_base^T v_P = R_base_imu R_map_imu^T v_imu + u on a known motion."""
    _, R_mb, theta, R_mi, _ = _motion(t)
    v_imu, v_P, theta_dot, omega = _rates(t)
    R_bi = rz(np.array(theta))
    u = lever_velocity(R_bi, omega, theta_dot, P_BASE, L_BASE_IMU)
    assert np.allclose(R_mb.T @ v_P, R_bi @ R_mi.T @ v_imu + u, atol=1e-6)
    assert np.linalg.norm(u) > 0.5  # the lever terms matter on this motion
    # without the head's own rate the base point would seem to slide
    u_wrong = lever_velocity(R_bi, omega, 0.0, P_BASE, L_BASE_IMU)
    assert np.linalg.norm(R_bi @ R_mi.T @ v_imu + u_wrong - R_mb.T @ v_P) > 1.0


def test_factor_error_is_the_side_slip_of_the_base_point() -> None:
    """Gyro (with the Earth rate) at 400 Hz and encoder at 100 Hz from the motion: the factor's
    unwhitened error at the true state is the true lateral/vertical velocity of P in base axes."""
    import gtsam
    from gtsam.symbol_shorthand import V, X

    cfg = config_from_dict({"live": {"nhc.enabled": True, "nhc.point_base": P_BASE.tolist(), "nhc.min_speed_mps": 1.0},
                            "extrinsics": {"l_base_imu": L_BASE_IMU.tolist()}})
    w_ie = np.array([0.0, 4.9e-5, 5.4e-5])
    buf, head = ImuBuffer(), HeadAngleTrack()
    vc = VehicleConstraint(cfg, head, buf)
    for tk in np.arange(0.0, 3.0, 0.0025):
        R_mi = _motion(tk)[3]
        buf.append(int(round(tk * NS)), _rates(tk)[3] + R_mi.T @ w_ie, np.zeros(3))
    for tk in np.arange(0.0, 3.0, 0.01):
        head.add(int(round(tk * NS)), float((_motion(tk)[2] + np.pi) % (2 * np.pi) - np.pi))
    t = 2.0013
    _, R_mb, _, R_mi, p_mi = _motion(t)
    v_imu, v_P, _, _ = _rates(t)
    nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R_mi), p_mi), v_imu)
    f = vc.factor(X(1), V(1), int(round(t * NS)), nav, gtsam.imuBias.ConstantBias(), np.ones(3), w_ie)
    values = gtsam.Values()
    values.insert(X(1), nav.pose())
    values.insert(V(1), v_imu)
    slip = (R_mb.T @ v_P)[1:3]
    assert np.linalg.norm(slip) > 0.3  # this motion slides: the check has something to see
    assert np.allclose(f.unwhitenedError(values), slip, atol=2e-3)
    # gates: too slow, no encoder angle at that time
    slow = gtsam.NavState(nav.pose(), v_imu * 0.1)
    assert vc.factor(X(1), V(1), int(round(t * NS)), slow, gtsam.imuBias.ConstantBias(), np.ones(3), w_ie) is None
    assert vc.factor(X(1), V(1), int(3.2 * NS), nav, gtsam.imuBias.ConstantBias(), np.ones(3), w_ie) is None
