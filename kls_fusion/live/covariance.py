"""Pose covariances: GTSAM's Pose3 tangent order <-> ROS PoseWithCovariance order.

GTSAM (Pose3, right perturbation, body tangent): a pose sample is
``T = T_hat * Exp(xi)``, ``xi = [omega (3), nu (3)]`` -- rotation first, both in the body
(imu) frame; to first order ``R = R_hat Exp(omega)`` and ``p = p_hat + R_hat nu``.

ROS (geometry_msgs/PoseWithCovariance): ``(x, y, z, rotX, rotY, rotZ)`` -- position error
in the parent (map) frame, then the rotation error about the fixed parent axes:
``p = p_hat + dp``, ``R = Exp(dtheta) R_hat``.

Hence ``[dp; dtheta] = J [omega; nu]`` with ``J = [[0, R_hat], [R_hat, 0]]`` and
``Sigma_ros = J Sigma_gtsam J^T``; the inverse uses ``J^-1 = J^T``.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3


def gtsam_to_ros_jacobian(R_map_imu: np.ndarray) -> np.ndarray:
    """J (6, 6) mapping a GTSAM Pose3 tangent [rot, trans] (body) to ROS [pos, rot] (map)."""
    J = np.zeros((6, 6))
    J[0:3, 3:6] = R_map_imu
    J[3:6, 0:3] = R_map_imu
    return J


def pose3_cov_to_ros(R_map_imu: np.ndarray, cov_gtsam: np.ndarray) -> np.ndarray:
    """ROS-order (x, y, z, rotX, rotY, rotZ) covariance (6, 6) from a GTSAM Pose3 marginal (6, 6)."""
    J = gtsam_to_ros_jacobian(np.asarray(R_map_imu, dtype=float))
    out = J @ np.asarray(cov_gtsam, dtype=float) @ J.T
    return 0.5 * (out + out.T)


def ros_cov_to_pose3(R_map_imu: np.ndarray, cov_ros: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pose3_cov_to_ros`: GTSAM Pose3 tangent covariance from a ROS one."""
    J = gtsam_to_ros_jacobian(np.asarray(R_map_imu, dtype=float))
    out = J.T @ np.asarray(cov_ros, dtype=float) @ J
    return 0.5 * (out + out.T)


def propagate_pose_cov(
    R_map_k: np.ndarray,
    R_map_t: np.ndarray,
    dp_k: np.ndarray,
    dt_s: float,
    cov_pose_k: np.ndarray,
    cov_vel_k: np.ndarray,
    cov_preint: np.ndarray,
) -> np.ndarray:
    """ROS-order covariance (6, 6) of the pose predicted from keyframe k to time t.

    Prediction (GTSAM NavState): ``R_t = R_k dR``, ``p_t = p_k + v_k dt + g dt^2/2 + R_k dp``.
    First-order errors, with GTSAM's keyframe marginals (``cov_pose_k`` Pose3 tangent
    [rot, trans] body, ``cov_vel_k`` map-frame velocity, treated as uncorrelated with the
    pose -- the cross term matters only over the < 1 s between keyframes) and the
    preintegration covariance ``cov_preint`` (its [rot, pos] 6x6 block, rotation in the body
    frame at t, position in the body frame at k):

    ``dtheta_map = R_k omega_k + R_t dtheta_pre``
    ``dp_map = -R_k [dp]x omega_k + R_k nu_k + dt dv_k + R_k dp_pre``.
    The effect of the bias uncertainty over one keyframe interval is neglected.
    """
    J = np.zeros((6, 9))
    J[0:3, 0:3] = -R_map_k @ so3.hat(dp_k)
    J[0:3, 3:6] = R_map_k
    J[0:3, 6:9] = dt_s * np.eye(3)
    J[3:6, 0:3] = R_map_k
    S = np.zeros((9, 9))
    S[0:6, 0:6] = cov_pose_k
    S[6:9, 6:9] = cov_vel_k
    out = J @ S @ J.T
    Jp = np.zeros((6, 6))
    Jp[0:3, 3:6] = R_map_k
    Jp[3:6, 0:3] = R_map_t
    out += Jp @ cov_preint[0:6, 0:6] @ Jp.T
    return 0.5 * (out + out.T)
