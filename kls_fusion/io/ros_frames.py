"""REP-105 frames of the nodes and of the offline trajectory bag: transforms and covariances.

Frames (names from the ``ros`` config section):

* ``map``: ENU at the datum (``frame.origin_lla`` or the first fixed GNSS epoch);
* ``odom``: continuous and drifting (REP-105): ``odom -> base_link`` is integrated from the
  estimated velocity and the body rate (:class:`OdomIntegrator`), so it never jumps when a
  GNSS epoch corrects the smoother; ``map -> odom`` carries the corrections.  With
  ``ros.odom_frame: ""`` the tree is ``map -> base_link``;
* ``base_link``: the vehicle; ``base_link -> imu`` is the rotating head:
  ``R_base_imu = Rz(encoder_sense * encoder angle + encoder_offset_deg) R_head_imu(axis_tilt_deg)``
  (:class:`kls_fusion.geometry.head.HeadModel`), the imu origin at ``R_base_imu l_base_imu``
  (``extrinsics.l_base_imu``, imu axes);
* ``imu -> scanner`` and ``imu -> gnss`` are fixed on the head (``/tf_static``): the
  scanner at ``l_scanner`` with ``R_imu_scanner = Rz(yaw) Ry(pitch) Rx(roll)`` of
  ``boresight_rpy_deg``, the antenna at ``l_gnss`` (imu axes).

Transforms are ``(parent, child, p (3,), q (4,) xyzw)``: the child's origin and axes in the
parent.  Covariances are ROS order (x, y, z, rotX, rotY, rotZ); pose covariances about the
parent's (map) axes, twist covariances in the child's axes (nav_msgs/Odometry).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.geometry import so3
from kls_fusion.geometry.head import encoder_readings, head_model, platform_samples

Transform = tuple[str, str, np.ndarray, np.ndarray]

FRAME_KEYS = ("map_frame", "odom_frame", "base_link_frame", "imu_frame", "scanner_frame", "gnss_frame")


def check_frames(cfg: Config) -> None:
    """ConfigError naming the key for an empty (odom may be empty), '/'-prefixed, spaced or repeated frame name."""
    seen: dict[str, str] = {}
    for key in FRAME_KEYS:
        name = getattr(cfg.ros, key)
        if key == "odom_frame" and name == "":
            continue
        if not name or name.startswith("/") or any(c.isspace() for c in name):
            raise ConfigError(f"config key 'ros.{key}': {name!r} is not a tf2 frame name "
                              "(non-empty, no leading '/', no spaces)")
        if name in seen:
            raise ConfigError(f"config key 'ros.{key}': frame {name!r} is also ros.{seen[name]}")
        seen[name] = key


def base_imu_transform(angle_rad: float, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(p_base_imu (3,), R_base_imu (3, 3)) of the head at encoder angle ``angle_rad`` (the head model of
    :func:`kls_fusion.geometry.head.head_model`: axis tilt, encoder zero offset and sense)."""
    from kls_fusion.geometry.head import head_model

    R = head_model(cfg.extrinsics).R_base_imu(np.array([angle_rad]))[0]
    return R @ np.asarray(cfg.extrinsics.l_base_imu, dtype=float), R


def boresight_matrix(rpy_deg: Any) -> np.ndarray:
    """R_imu_scanner = Rz(yaw) Ry(pitch) Rx(roll) (extrinsics.boresight_rpy_deg)."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float).reshape(3))
    return np.asarray(so3.euler_zyx_to_matrix(np.array(r), np.array(p), np.array(y)), dtype=float).reshape(3, 3)


def static_transforms(cfg: Config, *, l_gnss: Any = None, l_scanner: Any = None,
                      boresight_rpy_deg: Any = None) -> list[Transform]:
    """``imu -> scanner`` and ``imu -> gnss`` from the extrinsics (or the calibrated values given)."""
    ex, ros = cfg.extrinsics, cfg.ros
    ls = np.asarray(ex.l_scanner if l_scanner is None else l_scanner, dtype=float).reshape(3)
    lg = np.asarray(ex.l_gnss if l_gnss is None else l_gnss, dtype=float).reshape(3)
    from kls_fusion.geometry.head import scanner_axes_matrix

    M = scanner_axes_matrix(ex.scanner_axes) @ boresight_matrix(
        ex.boresight_rpy_deg if boresight_rpy_deg is None else boresight_rpy_deg)
    return [(ros.imu_frame, ros.scanner_frame, ls, so3.matrix_to_quat(M)),
            (ros.imu_frame, ros.gnss_frame, lg, np.array([0.0, 0.0, 0.0, 1.0]))]


def lever_pose_cov(cov_imu: np.ndarray, lever_map: np.ndarray) -> np.ndarray:
    """ROS-order pose covariance of a point rigidly at ``lever_map`` (map axes) from the imu.

    The point is ``p_imu + lever``; with the rotation error about the map axes,
    ``R' = Exp(dtheta) R``, the lever turns by ``dtheta x lever``, so
    ``[dp; dtheta]_point = J [dp; dtheta]_imu``, ``J = [[I, -[lever]x], [0, I]]``.
    """
    cov = np.asarray(cov_imu, dtype=float).reshape(6, 6)
    lever = np.asarray(lever_map, dtype=float)
    if not lever.any():
        return cov
    L = -so3.hat(lever)
    out = cov.copy()
    A = cov[0:3, 3:6] @ L.T
    out[0:3, 0:3] += A + A.T + L @ cov[3:6, 3:6] @ L.T
    out[0:3, 3:6] += L @ cov[3:6, 3:6]
    out[3:6, 0:3] = out[0:3, 3:6].T
    return out


def gyro_rate_variance(cfg: Config, imu_rate_hz: float) -> float:
    """Variance (rad/s)^2 of one bias-corrected gyro sample: white noise at the sample rate plus
    the bias instability (the residual of the smoother's bias estimate)."""
    rate = imu_rate_hz if imu_rate_hz > 0 else (cfg.imu.rate_hz or 400.0)
    return float(cfg.imu.gyro.noise_density**2 * rate + cfg.imu.gyro.bias_instability**2)


def velocity_cov_map(pose: Any) -> np.ndarray | None:
    """The map-frame velocity covariance (3, 3) of a live pose, or None when the engine gives none.

    ``pose.cov_vel`` when the engine provides it; else the keyframe's velocity marginal plus the
    preintegration's velocity block rotated to the map (the arguments the engine keeps for the
    lazy pose covariance).
    """
    cov = getattr(pose, "cov_vel", None)
    if cov is not None:
        return np.asarray(cov, dtype=float).reshape(3, 3)
    args = getattr(pose, "_cov_args", None)
    try:
        R_k, cov_vel, preint = np.asarray(args[0]), np.asarray(args[5]), np.asarray(args[6])  # type: ignore[index]
        out = cov_vel.reshape(3, 3) + R_k @ preint[6:9, 6:9] @ R_k.T
    except (TypeError, IndexError, ValueError):
        return None
    return np.asarray(0.5 * (out + out.T))


def twist_cov(R_map_child: np.ndarray, cov_v_map: np.ndarray | None, var_gyro: float, R_child_imu: np.ndarray,
              lever_child: np.ndarray | None = None) -> np.ndarray:
    """Twist covariance (6, 6) in the child frame (linear m/s, angular rad/s).

    Linear: ``R^T cov_v R`` of the map velocity (zeros when unknown) plus, for a child away
    from the imu, the lever term ``[l]x cov_w [l]x^T`` (``v_child = v_imu - w x l``);
    angular: the gyro variance, isotropic (the same in every frame; ``R_child_imu`` kept for
    the signature).
    """
    cov = np.zeros((6, 6))
    if cov_v_map is not None:
        cov[0:3, 0:3] = R_map_child.T @ cov_v_map @ R_map_child
    if lever_child is not None and np.asarray(lever_child).any():
        L = so3.hat(np.asarray(lever_child, dtype=float))
        cov[0:3, 0:3] += var_gyro * (L @ L.T)
        cov[0:3, 3:6] = var_gyro * L  # v = v_imu - w x l = v_imu + [l]x w
        cov[3:6, 0:3] = cov[0:3, 3:6].T
    cov[3, 3] = cov[4, 4] = cov[5, 5] = var_gyro
    return cov


@dataclass
class ChildState:
    """The Odometry child (base_link or imu) at one sample: pose in map, twist in the child."""

    t_ns: int
    p: np.ndarray  # (3,) in map
    R: np.ndarray  # (3, 3) child -> map
    v: np.ndarray  # (3,) m/s, child axes
    w: np.ndarray  # (3,) rad/s, child axes
    pose_cov: np.ndarray  # (6, 6) ROS order, map axes
    twist_cov: np.ndarray  # (6, 6) child axes


def base_state(pose: Any, R_base_imu: np.ndarray, l_base_imu: np.ndarray, theta_dot: float, var_gyro: float,
               cov_v_map: np.ndarray | None) -> ChildState:
    """base_link from a live imu pose (``pose``: p, R_map_imu, v map, omega imu axes, cov) and the head.

    ``p_base = p_imu - R_map_imu l``; ``R_map_base = R_map_imu R_base_imu^T``;
    ``v_base = v_imu - R_map_imu (omega x l)`` in base axes; ``w_base = R_base_imu omega -
    theta_dot e_z`` (the head turns at ``theta_dot`` about base z).
    """
    R_mi = pose.R_map_imu
    lever_map = R_mi @ l_base_imu
    R_mb = R_mi @ R_base_imu.T
    omega = np.asarray(pose.omega, dtype=float)
    v_map = np.asarray(pose.v, dtype=float) - R_mi @ (so3.hat(omega) @ l_base_imu)
    w_b = R_base_imu @ omega - np.array([0.0, 0.0, theta_dot])
    lever_b = R_base_imu @ l_base_imu
    return ChildState(
        t_ns=int(pose.t_ns), p=np.asarray(pose.p, dtype=float) - lever_map, R=R_mb, v=R_mb.T @ v_map, w=w_b,
        pose_cov=lever_pose_cov(pose.cov, -lever_map),
        twist_cov=twist_cov(R_mb, cov_v_map, var_gyro, R_base_imu, lever_b),
    )


def imu_state(pose: Any, var_gyro: float, cov_v_map: np.ndarray | None) -> ChildState:
    R = pose.R_map_imu
    return ChildState(t_ns=int(pose.t_ns), p=np.asarray(pose.p, dtype=float), R=R, v=R.T @ np.asarray(pose.v),
                      w=np.asarray(pose.omega, dtype=float), pose_cov=np.asarray(pose.cov),
                      twist_cov=twist_cov(R, cov_v_map, var_gyro, np.eye(3)))


class OdomIntegrator:
    """``odom -> base_link`` integrated from the base's velocity and the head's rotation (continuous, drifts).

    The first pose (and the first after :meth:`reset` or a gap over ``max_gap_s``) sets the
    odom frame equal to map there.  Each step turns the base by
    ``R_base_imu(k-1) Exp(omega dt) R_base_imu(k)^T`` (the gyro's increment seen through the
    two encoder angles: exact for the rotating head, no encoder-rate estimate) and moves it
    by the trapezoid of the base velocity in odom axes.  ``map_to_odom`` is
    ``T_map_base T_odom_base^-1``: the smoother's corrections, what REP-105 puts between map
    and odom.
    """

    def __init__(self, max_gap_s: float = 1.0) -> None:
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.reset()

    def reset(self) -> None:
        self.t_ns: int | None = None
        self.p = np.zeros(3)
        self.R = np.eye(3)
        self._v_odom = np.zeros(3)
        self._omega = np.zeros(3)
        self._R_bi = np.eye(3)

    def step(self, s: ChildState, R_base_imu: np.ndarray, omega_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p_odom_base, R_odom_base) at ``s`` (base_link), the head at ``R_base_imu``, gyro ``omega_imu``."""
        omega = np.asarray(omega_imu, dtype=float)
        if self.t_ns is None or s.t_ns < self.t_ns or s.t_ns - self.t_ns > self.max_gap_ns:
            self.p, self.R = s.p.copy(), s.R.copy()  # (re)anchored: odom = map here
        elif s.t_ns > self.t_ns:
            dt = (s.t_ns - self.t_ns) / 1e9
            dR = self._R_bi @ so3.exp(0.5 * (self._omega + omega) * dt) @ R_base_imu.T
            R_new = self.R @ dR
            self.p = self.p + 0.5 * (self._v_odom + R_new @ s.v) * dt
            self.R = R_new
        else:
            return self.p, self.R
        self.t_ns, self._omega, self._R_bi = s.t_ns, omega.copy(), R_base_imu.copy()
        self._v_odom = self.R @ s.v
        return self.p, self.R

    def map_to_odom(self, s: ChildState) -> tuple[np.ndarray, np.ndarray]:
        """(p_map_odom, R_map_odom) with the base at ``s`` in map and at the integrated pose in odom."""
        R_mo = s.R @ self.R.T
        return s.p - R_mo @ self.p, R_mo


TRAJECTORY_BAG_TOPICS = {"/kls/odometry": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage",
                         "/tf_static": "tf2_msgs/msg/TFMessage"}


def sigma_to_pose_cov(sigma: np.ndarray, R_map_imu: np.ndarray) -> np.ndarray:
    """(n, 6, 6) ROS-order pose covariances from navigation 1-sigma rows (n, 9): east, north, up (m),
    velocity (m/s), roll, pitch, heading (deg).  Heading is about the map's up axis; roll and
    pitch about the body's forward and right axes turned into map x, y by the heading."""
    sig = np.asarray(sigma, dtype=float)
    n = sig.shape[0]
    cov = np.zeros((n, 6, 6))
    cov[:, [0, 1, 2], [0, 1, 2]] = sig[:, 0:3] ** 2
    r2, p2 = np.radians(sig[:, 6]) ** 2, np.radians(sig[:, 7]) ** 2
    psi = np.arctan2(R_map_imu[:, 1, 0], R_map_imu[:, 0, 0])  # body x heading in ENU
    c, s = np.cos(psi), np.sin(psi)
    cov[:, 3, 3] = c * c * r2 + s * s * p2
    cov[:, 4, 4] = s * s * r2 + c * c * p2
    cov[:, 3, 4] = cov[:, 4, 3] = c * s * (r2 - p2)
    cov[:, 5, 5] = np.radians(sig[:, 8]) ** 2
    return cov


def trajectory_bag_messages(cfg: Config, poses: Any, velocity_map: np.ndarray, omega_body: np.ndarray, *,
                            frame_angles: Any = None, sigma: np.ndarray | None = None, l_gnss: Any = None,
                            l_scanner: Any = None, boresight_rpy_deg: Any = None,
                            types: Any = None) -> Any:
    """(topic, t_ns, message) of the offline trajectory bag, in time order (a generator).

    The same frames as the live node: ``/tf_static`` imu -> scanner, imu -> gnss (the
    calibrated values given, else the configured ones) first; per pose ``/tf`` map -> odom
    (identity: the smoothed trajectory has no jumps, so odom equals map), odom -> base_link
    and base_link -> imu (the encoder angle interpolated at the pose; without ``frame_angles``
    map -> imu is the only dynamic transform) and ``/kls/odometry`` of the Odometry's child
    (``ros.odometry_child``) with the pose covariance from ``sigma`` (rows of
    navigation_sigma; zeros without) and the twist covariance (velocity sigma rotated into
    the child; the gyro's rate variance).
    """
    from msg_adapters.builders import odometry_msg, tf_message

    ros = cfg.ros
    n = len(poses)
    R = so3.quat_to_matrix(poses.q)
    v_map = np.asarray(velocity_map, dtype=float)
    w = np.asarray(omega_body, dtype=float)
    pose_cov = sigma_to_pose_cov(sigma, R) if sigma is not None else np.zeros((n, 6, 6))
    cov_v = np.zeros((n, 3, 3))
    if sigma is not None:
        cov_v[:, [0, 1, 2], [0, 1, 2]] = np.asarray(sigma, dtype=float)[:, 3:6] ** 2
    var_w = gyro_rate_variance(cfg, cfg.imu.rate_hz or 400.0)
    t0 = int(poses.t_ns[0]) if n else 0
    static = static_transforms(cfg, l_gnss=l_gnss, l_scanner=l_scanner, boresight_rpy_deg=boresight_rpy_deg)
    yield "/tf_static", t0, tf_message([(t0, a, b, p, q) for a, b, p, q in static], types=types)
    have_angles = frame_angles is not None and len(frame_angles) >= 2
    if have_angles:  # the head model (geometry.head: axis tilt, encoder zero offset and sense, l_base_imu)
        head = head_model(cfg.extrinsics)
        enc, enc_rate = encoder_readings(frame_angles.t_ns, frame_angles.angle, poses.t_ns)
        base = platform_samples(head, poses.t_ns, poses.p, R, v_map, w, enc, enc_rate)
        R_bi, R_mb, p_mb, w_b = base.R_base_imu, base.R_map_base, base.p_map_base, base.omega_base
        lever_map = np.einsum("nij,j->ni", R, head.l_base_imu)
        v_b = np.einsum("nji,nj->ni", R_mb, base.v_map)
        p_bi = np.einsum("nij,j->ni", R_bi, head.l_base_imu)
        q_mb_all, q_bi_all = so3.matrix_to_quat(R_mb), so3.matrix_to_quat(R_bi)
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    zero = np.zeros(3)
    for i in range(n):
        t = int(poses.t_ns[i])
        if have_angles:
            q_mb = q_mb_all[i]
            if ros.odom_frame:
                tfs = [(t, ros.map_frame, ros.odom_frame, zero, identity),
                       (t, ros.odom_frame, ros.base_link_frame, p_mb[i], q_mb)]
            else:
                tfs = [(t, ros.map_frame, ros.base_link_frame, p_mb[i], q_mb)]
            tfs.append((t, ros.base_link_frame, ros.imu_frame, p_bi[i], q_bi_all[i]))
        else:
            tfs = [(t, ros.map_frame, ros.imu_frame, poses.p[i], poses.q[i])]
        yield "/tf", t, tf_message(tfs, types=types)
        if ros.odometry_child == "base_link" and have_angles:
            pc = lever_pose_cov(pose_cov[i], -lever_map[i])
            tc = twist_cov(R_mb[i], cov_v[i], var_w, R_bi[i], p_bi[i])
            msg = odometry_msg(t, p_mb[i], q_mb, frame_id=ros.map_frame, child_frame_id=ros.base_link_frame,
                               pose_cov=pc, v=v_b[i], w=w_b[i], twist_cov=tc, types=types)
        else:
            tc = twist_cov(R[i], cov_v[i], var_w, np.eye(3))
            msg = odometry_msg(t, poses.p[i], poses.q[i], frame_id=ros.map_frame, child_frame_id=ros.imu_frame,
                               pose_cov=pose_cov[i], v=R[i].T @ v_map[i], w=w[i], twist_cov=tc, types=types)
        yield "/kls/odometry", t, msg
