"""Strapdown mechanization in the local ENU map frame (earth-fixed), vectorized.

Model (MATH.md, "Strapdown model in a local ENU frame")::

    p_dot = v
    v_dot = R f + g(p) - 2 w_ie x v
    R_dot = R hat(omega) - hat(w_ie) R         (= R hat(omega - R^T w_ie))

with ``R`` = R_map_imu, ``f`` the specific force and ``omega`` the angular rate measured in
imu axes (bias- and scale-corrected), ``g`` the gravity vector of
:func:`kls_fusion.geometry.earth.gravity_enu` and ``w_ie`` the Earth rate in map axes.

Integration between samples j and j+1 (``dt = t_{j+1} - t_j``), with omega and f taken as
linear in time between the samples (second-order accurate, exact for linear rates):

- rotation: exact factorization ``R(t) = Exp(-w_ie (t - t0)) R(t0) Q(t)``, ``Q_dot = Q hat(omega)``;
  body increment ``phi_j = (omega_j + omega_{j+1}) dt / 2 + (omega_j x omega_{j+1}) dt^2 / 12``
  (the coning term of a linear rate); the products ``Q_j`` are formed by a parallel prefix
  scan of rotation matrices (log2(m) batched products, no Python loop over samples);
- velocity/position: ``a_j = R_j f_j + g(p_j) - 2 w_ie x v_j`` linear in time between samples:
  ``v_{j+1} = v_j + (a_j + a_{j+1}) dt / 2``, ``p_{j+1} = p_j + v_j dt + (2 a_j + a_{j+1}) dt^2 / 6``.
  Gravity and Coriolis depend on p and v; they are evaluated on a first pass (gravity at the
  start point, Coriolis from the start velocity) and the pass is repeated once with the
  first-pass p and v; over a chunk of <= 0.5 s the remaining error is far below 1e-9 m/s^2.

Everything is batched over leading axes (e.g. a bank of H filters): states ``R (..., 3, 3)``,
``v, p (..., 3)``; sample series ``omega, f (..., m+1, 3)`` over common times ``t (m+1,)``.
Times are float64 seconds relative to a reference epoch (see MATH.md, "Time").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import A_WGS84, earth_rate_enu, gravity_enu, normal_gravity

__all__ = [
    "Trajectory",
    "correct_imu",
    "rotation_increments",
    "cumulative_rotation_product",
    "propagate",
    "integrate",
    "gravity_gradient",
]

CHUNK_SAMPLES = 200  # samples per vectorized chunk in integrate(); 0.5 s at 400 Hz


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Nominal navigation states at sample times.

    R_map_imu (..., m, 3, 3); v_map, p_map (..., m, 3) in m/s and m (map ENU);
    f_map (..., m, 3): specific force rotated into the map frame, R f (m/s^2).
    """

    R_map_imu: np.ndarray
    v_map: np.ndarray
    p_map: np.ndarray
    f_map: np.ndarray


def correct_imu(
    gyro: np.ndarray,
    accel: np.ndarray,
    gyro_bias: np.ndarray,
    accel_bias: np.ndarray,
    gyro_scale: np.ndarray | None = None,
    accel_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Invert the IMU model ``m = (I + S) x + b``: ``x = (m - b) / (1 + s)`` per axis.

    gyro, accel (..., m, 3) measured rad/s and m/s^2 (imu axes); biases and diagonal scale
    factors ``s`` (..., 3) broadcast over the sample axis.  Returns (omega, f) of gyro's shape.
    """
    gb = np.asarray(gyro_bias, dtype=float)[..., None, :]
    ab = np.asarray(accel_bias, dtype=float)[..., None, :]
    omega = np.asarray(gyro, dtype=float) - gb
    f = np.asarray(accel, dtype=float) - ab
    if gyro_scale is not None:
        omega = omega / (1.0 + np.asarray(gyro_scale, dtype=float)[..., None, :])
    if accel_scale is not None:
        f = f / (1.0 + np.asarray(accel_scale, dtype=float)[..., None, :])
    return omega, f


def rotation_increments(omega: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Body rotation vectors (..., m, 3) over the m steps of rates omega (..., m+1, 3) rad/s.

    ``phi_j = (w_j + w_{j+1}) dt_j / 2 + (w_j x w_{j+1}) dt_j^2 / 12``: the rotation vector
    of a rate varying linearly over the step, to third order in dt.  dt (m,) seconds.
    """
    w0 = omega[..., :-1, :]
    w1 = omega[..., 1:, :]
    dt = np.asarray(dt, dtype=float)[:, None]
    out: np.ndarray = 0.5 * (w0 + w1) * dt + np.cross(w0, w1) * (dt * dt / 12.0)
    return out


def cumulative_rotation_product(R: np.ndarray) -> np.ndarray:
    """Inclusive prefix products ``P_j = R_0 R_1 ... R_j`` along axis -3 of rotations (..., m, 3, 3).

    Hillis-Steele scan: ceil(log2 m) batched matrix products, each combining an earlier
    partial product (left) with a later one (right), so the order of the non-commutative
    product is kept.  Rounding keeps the result orthonormal to ~1e-15 for m <= 1e4.
    """
    out = np.array(R, dtype=float, copy=True)
    m = out.shape[-3]
    d = 1
    while d < m:
        out[..., d:, :, :] = out[..., :-d, :, :] @ out[..., d:, :, :]
        d *= 2
    return out


def _kinematics(
    a: np.ndarray, v0: np.ndarray, p0: np.ndarray, dt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """v, p (..., m+1, 3) from accelerations a (..., m+1, 3) linear between samples."""
    dtc = dt[:, None]
    dv = 0.5 * (a[..., :-1, :] + a[..., 1:, :]) * dtc
    v = np.concatenate([v0[..., None, :], v0[..., None, :] + np.cumsum(dv, axis=-2)], axis=-2)
    dp = v[..., :-1, :] * dtc + (2.0 * a[..., :-1, :] + a[..., 1:, :]) * (dtc * dtc / 6.0)
    p = np.concatenate([p0[..., None, :], p0[..., None, :] + np.cumsum(dp, axis=-2)], axis=-2)
    return v, p


def propagate(
    R0: np.ndarray,
    v0: np.ndarray,
    p0: np.ndarray,
    t: np.ndarray,
    omega: np.ndarray,
    f: np.ndarray,
    origin_lla: np.ndarray,
    w_ie: np.ndarray | None = None,
) -> Trajectory:
    """Integrate the strapdown equations over samples ``t`` from the state at ``t[0]``.

    Args:
        R0: (..., 3, 3) R_map_imu at t[0]; v0, p0: (..., 3) map velocity (m/s), position (m).
        t: (m+1,) sample times, seconds (relative to any reference).
        omega, f: (..., m+1, 3) corrected angular rate (rad/s) and specific force (m/s^2)
            in imu axes at the samples (see :func:`correct_imu`).
        origin_lla: map origin (lat deg, lon deg, h m), for gravity.
        w_ie: (3,) Earth rate in map axes; default from the origin latitude.

    Returns: the :class:`Trajectory` at all m+1 samples (sample 0 = the given state).
    Intended for chunks of up to about a second (see the module docstring); use
    :func:`integrate` for long series.
    """
    origin_lla = np.asarray(origin_lla, dtype=float)
    if w_ie is None:
        w_ie = earth_rate_enu(np.radians(origin_lla[0]))
    t = np.asarray(t, dtype=float)
    dt = np.diff(t)
    R0 = np.asarray(R0, dtype=float)
    batch = R0.shape[:-2]
    # rotation: body prefix products, then the Earth-rate factor on the left
    phi = rotation_increments(omega, dt)
    ident = np.broadcast_to(np.eye(3), batch + (1, 3, 3))
    Q = np.concatenate([ident, cumulative_rotation_product(so3.exp(phi))], axis=-3) if phi.shape[-2] else ident
    R0 = so3.quat_to_matrix(so3.matrix_to_quat(R0))  # re-orthonormalize the start
    E = so3.exp(-np.asarray(w_ie)[None, :] * (t - t[0])[:, None])  # (m+1, 3, 3)
    R = E @ (R0[..., None, :, :] @ Q)
    f_map = np.einsum("...ij,...j->...i", R, f)
    # velocity/position: two passes for gravity(p) and Coriolis(v)
    v0 = np.broadcast_to(np.asarray(v0, dtype=float), batch + (3,))
    p0 = np.broadcast_to(np.asarray(p0, dtype=float), batch + (3,))
    g0 = gravity_enu(p0.reshape(-1, 3), origin_lla).reshape(batch + (1, 3))
    a = f_map + g0 - 2.0 * np.cross(w_ie, v0)[..., None, :]
    v, p = _kinematics(a, v0, p0, dt)
    g = gravity_enu(p.reshape(-1, 3), origin_lla).reshape(p.shape)
    a = f_map + g - 2.0 * np.cross(w_ie, v)
    v, p = _kinematics(a, v0, p0, dt)
    return Trajectory(R, v, p, f_map)


def integrate(
    t: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    R0: np.ndarray,
    v0: np.ndarray,
    p0: np.ndarray,
    origin_lla: np.ndarray,
    *,
    gyro_bias: np.ndarray | None = None,
    accel_bias: np.ndarray | None = None,
    chunk: int = CHUNK_SAMPLES,
) -> Trajectory:
    """Free-inertial navigation over a whole series (no batch axis), chunk by chunk.

    t (n,) seconds; gyro, accel (n, 3) measured rad/s, m/s^2 in imu axes; constant biases
    (3,) subtracted if given; R0 (3, 3) R_map_imu, v0, p0 (3,) at t[0].  Returns the
    :class:`Trajectory` (n samples).
    """
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    omega, f = correct_imu(
        gyro, accel, np.zeros(3) if gyro_bias is None else gyro_bias, np.zeros(3) if accel_bias is None else accel_bias
    )
    R_out = np.empty((n, 3, 3))
    v_out = np.empty((n, 3))
    p_out = np.empty((n, 3))
    f_out = np.empty((n, 3))
    R, v, p = np.asarray(R0, dtype=float), np.asarray(v0, dtype=float), np.asarray(p0, dtype=float)
    start = 0
    while True:
        stop = min(start + chunk, n - 1)
        sl = slice(start, stop + 1)
        tr = propagate(R, v, p, t[sl], omega[sl], f[sl], origin_lla)
        R_out[sl], v_out[sl], p_out[sl], f_out[sl] = tr.R_map_imu, tr.v_map, tr.p_map, tr.f_map
        if stop >= n - 1:
            break
        R, v, p = tr.R_map_imu[-1], tr.v_map[-1], tr.p_map[-1]
        start = stop
    return Trajectory(R_out, v_out, p_out, f_out)


def gravity_gradient(origin_lla: np.ndarray) -> np.ndarray:
    """d g / d p (3, 3) in map axes near the origin, (1/s^2): diag(-g/r, -g/r, 2g/r).

    Horizontal: the gravity vector tilts towards the Earth's centre (g/r); vertical: normal
    gravity decreases with height by about 2g/a (the vertical-channel instability term).
    """
    o = np.asarray(origin_lla, dtype=float)
    g = float(normal_gravity(np.radians(o[0]), o[2]))
    r = A_WGS84 + o[2]
    return np.diag([-g / r, -g / r, 2.0 * g / r])
