"""Custom GTSAM factors of the live smoother (pure error functions with analytic Jacobians).

``scaled_imu_factor``: GTSAM's ``CombinedImuFactor`` extended by the gyro z scale-factor
error ``s`` (a Vector1 key): the rotating head turns at +-2.6 rad/s about imu z, so a
scale error of a few hundred ppm is a "bias" ``s * omega_z`` that flips sign at every
reversal -- far faster than any bias random walk.  Within one keyframe interval it acts
as a constant extra gyro-z bias ``s * w_z`` (``w_z`` the mean measured z rate of the
interval), so the factor evaluates the combined IMU factor with both biases shifted by
``delta = [0, 0, 0, 0, 0, s * w_z]`` (accelerometer first, as ``ConstantBias.vector()``):
the preintegration sees the shifted bias, the bias random-walk term (B_j - B_i) is
unchanged.  Jacobian w.r.t. s: ``(H_Bi + H_Bj)[:, 5] * w_z``.

``joint_prior_factor``: a Gaussian prior over (X, V, B) and further vector keys (the scale
error S, the lever arm L) with a full covariance -- the marginal of the newest state when
the smoother restarts (GTSAM's Python wheel has no JacobianFactor constructor for more than
three keys).  Error ``L^T [Log(X0^-1 X); V - V0; B - B0; S - S0; ...]`` with
``L L^T = Sigma^-1`` (unit noise); the Pose3 part's Jacobian comes from
``Pose3.localCoordinates``.

``velocity_constraint_factor``: vehicle motion constraints on a keyframe's (X, V).  The
velocity of a point P of the vehicle (the no-side-slip point of ``live.nhc.point_base``),
expressed in ``base_link`` axes, is ``w_P = R_base_imu R_map_imu^T v_map + u`` where ``u``
(base axes, m/s) is the lever-arm velocity of P relative to the imu origin, computed by the
engine from the measured body rate and held constant in the factor.  The error is the
selected components of ``w_P``: rows (1, 2) -- lateral and vertical -- are the
non-holonomic constraint (NHC) of a wheeled vehicle, rows (0, 1, 2) a zero-velocity
constraint (not used by the engine: see its module doc).  Jacobians (Pose3 retract R Exp(dtheta), body (rot, trans) order):
``d w_P / d dtheta = R_base_imu [R^T v]_x``, ``d w_P / d dt = 0``, ``d w_P / d v = R_base_imu R^T``.

All are checked against central differences through GTSAM's retract in the tests.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from kls_fusion.geometry.so3 import hat

_IMU_DIMS = (6, 3, 6, 3, 6, 6)


def _bias(v: np.ndarray) -> Any:
    """ConstantBias from a 6-vector (accelerometer, gyro)."""
    import gtsam

    return gtsam.imuBias.ConstantBias(v[0:3], v[3:6])


def scaled_imu_factor(keys: tuple[int, int, int, int, int, int, int], pim: Any, w_z: float) -> Any:
    """CustomFactor on (X_i, V_i, X_j, V_j, B_i, B_j, S) for preintegration ``pim``.

    ``w_z``: mean measured gyro z rate (rad/s) over the interval; S is a Vector1 holding
    the scale-factor error s (measured = (1 + s) true on z).
    """
    import gtsam

    base = gtsam.CombinedImuFactor(*keys[:6], pim)
    noise = base.noiseModel()  # gtsam 4.3: from pim.residualCovariance(), not preintMeasCov()
    kx_i, kv_i, kx_j, kv_j, kb_i, kb_j, ks = keys
    w = float(w_z)

    def error(this: Any, values: Any, H: Any) -> np.ndarray:
        s = float(values.atVector(ks)[0])
        shift = np.zeros(6)
        shift[5] = s * w
        bi = _bias(values.atConstantBias(kb_i).vector() + shift)
        bj = _bias(values.atConstantBias(kb_j).vector() + shift)
        xi, vi = values.atPose3(kx_i), values.atVector(kv_i)
        xj, vj = values.atPose3(kx_j), values.atVector(kv_j)
        if H is None:
            return base.evaluateError(xi, vi, xj, vj, bi, bj)
        Hs = [np.zeros((15, d), order="F") for d in _IMU_DIMS]
        e = base.evaluateError(xi, vi, xj, vj, bi, bj, *Hs)
        for k in range(6):
            H[k] = Hs[k]
        H[6] = ((Hs[4][:, 5] + Hs[5][:, 5]) * w).reshape(15, 1)
        return e

    return gtsam.CustomFactor(noise, list(keys), error)


def joint_prior_factor(keys: tuple[int, int, int], pose: Any, vel: np.ndarray, bias: Any,
                       extra: list[tuple[int, np.ndarray]], cov: np.ndarray) -> Any:
    """CustomFactor: N(mean, cov) over (X, V, B) and the vector keys of ``extra``.

    keys: (X, V, B); extra: [(key, mean vector), ...] (e.g. the scale error S (1,), the
    lever arm L (3,)); cov (15 + sum of extra sizes) square, in the tangent order
    [Pose3 (rot, trans) body, velocity map, bias (acc, gyro), extras in order].
    """
    import gtsam

    cov = 0.5 * (np.asarray(cov, dtype=float) + np.asarray(cov, dtype=float).T)
    n = cov.shape[0]
    sizes = [np.asarray(v).size for _, v in extra]
    if n != 15 + sum(sizes):
        raise ValueError(f"joint prior: covariance is {n}x{n}, the keys need {15 + sum(sizes)}")
    info = np.linalg.inv(cov)
    L = np.linalg.cholesky(0.5 * (info + info.T))
    A = np.ascontiguousarray(L.T)  # A^T A = information
    kx, kv, kb = keys
    v0 = np.asarray(vel, dtype=float).copy()
    b0 = bias.vector().copy()
    means = [np.asarray(v, dtype=float).reshape(-1).copy() for _, v in extra]
    offs = np.cumsum([15] + sizes)
    pose0 = pose

    def error(this: Any, values: Any, H: Any) -> np.ndarray:
        x = values.atPose3(kx)
        delta = np.empty(n)
        if H is None:
            delta[0:6] = pose0.localCoordinates(x)
        else:
            Hp = np.zeros((6, 6), order="F")
            delta[0:6] = pose0.localCoordinates(x, None, Hp)
        delta[6:9] = values.atVector(kv) - v0
        delta[9:15] = values.atConstantBias(kb).vector() - b0
        for j, (key, _) in enumerate(extra):
            delta[offs[j]:offs[j + 1]] = values.atVector(key) - means[j]
        if H is not None:
            H[0] = A[:, 0:6] @ Hp
            H[1] = A[:, 6:9].copy()
            H[2] = A[:, 9:15].copy()
            for j in range(len(extra)):
                H[3 + j] = A[:, offs[j]:offs[j + 1]].copy()
        e: np.ndarray = A @ delta
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), [kx, kv, kb] + [k for k, _ in extra], error)


def velocity_constraint_factor(keys: tuple[int, int], R_base_imu: np.ndarray, u_base: np.ndarray,
                               rows: tuple[int, ...], sigmas: np.ndarray | list[float]) -> Any:
    """CustomFactor on (X, V): selected base-axes components of the vehicle point's velocity.

    keys: (Pose3 of imu in map, map velocity of the imu origin (3,) m/s); R_base_imu (3, 3)
    at the keyframe (from the encoder); u_base (3,) m/s: velocity of the constrained point
    relative to the imu origin, base axes; rows: components kept (1 = lateral y, 2 =
    vertical z, 0 = forward x); sigmas: one 1-sigma (m/s) per row.  Error (len(rows),) m/s
    before whitening: ``(R_base_imu R_map_imu^T v + u_base)[rows]``.
    """
    import gtsam

    sig = np.asarray(sigmas, dtype=float).reshape(-1)
    if sig.shape[0] != len(rows) or not np.all(sig > 0):
        raise ValueError(f"velocity constraint: need {len(rows)} positive sigmas, got {sigmas!r}")
    A = np.ascontiguousarray(np.asarray(R_base_imu, dtype=float)[list(rows)])  # (m, 3)
    u = np.asarray(u_base, dtype=float)[list(rows)].copy()
    kx, kv = keys
    m = len(rows)

    def error(this: Any, values: Any, H: Any) -> np.ndarray:
        R = values.atPose3(kx).rotation().matrix()
        v = values.atVector(kv)
        w = R.T @ v  # imu origin velocity, imu axes
        if H is not None:
            wx = hat(w)
            Hx = np.zeros((m, 6), order="F")
            Hx[:, 0:3] = A @ wx
            H[0] = Hx
            H[1] = A @ R.T
        e: np.ndarray = A @ w + u
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas(sig), [kx, kv], error)
