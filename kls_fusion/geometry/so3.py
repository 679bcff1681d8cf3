"""SO(3) maps, vectorized over leading axes.

Conventions: rotation vectors ``phi`` (..., 3) in rad; rotation matrices (..., 3, 3);
quaternions Hamilton (..., 4) in (x, y, z, w) order; right perturbation
``R Exp(delta)`` unless a function says otherwise.  :func:`exp` and :func:`matrix_to_quat` take
one rotation in scalar arithmetic (the same formulas; a per-message cost of microseconds).
"""
from __future__ import annotations

import math

import numpy as np


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (..., 3, 3) of vectors (..., 3): hat(a) @ b = a x b."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (uses the antisymmetric part)."""
    m = np.asarray(m, dtype=float)
    out: np.ndarray = 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )
    return out


def _coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a = sin(t)/t, b = (1 - cos t)/t^2, c = (t - sin t)/t^3 with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / (ts**3))
    return a, b, c


def exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    if phi.shape == (3,):
        return _exp_one(phi)
    theta = np.linalg.norm(phi, axis=-1)
    a, b, _ = _coeffs(theta)
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    out: np.ndarray = eye + a[..., None, None] * K + b[..., None, None] * (K @ K)
    return out


def _exp_one(phi: np.ndarray) -> np.ndarray:
    """:func:`exp` of one rotation vector (3,) with the coefficients of :func:`_coeffs` in scalars."""
    x, y, z = phi.tolist()
    t = math.sqrt(x * x + y * y + z * z)
    t2 = t * t
    if t < 1e-4:
        a, b = 1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    out: np.ndarray = np.eye(3) + a * K + b * (K @ K)
    return out


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of rotation matrices (..., 3, 3); robust near 0 and pi."""
    return quat_to_rotvec(matrix_to_quat(R))


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Jr(phi) with Exp(phi + d) ~= Exp(phi) Exp(Jr(phi) d); shape (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    _, b, c = _coeffs(theta)
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    out: np.ndarray = eye - b[..., None, None] * K + c[..., None, None] * (K @ K)
    return out


def right_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of :func:`right_jacobian`: Log(Exp(phi) Exp(d)) ~= phi + Jr^-1(phi) d."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    # coefficient of K^2: 1/t^2 - (1 + cos t) / (2 t sin t)
    d = np.where(
        small,
        1.0 / 12.0 + theta**2 / 720.0,
        1.0 / (ts * ts) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)),
    )
    K = hat(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    out: np.ndarray = eye + 0.5 * K + d[..., None, None] * (K @ K)
    return out


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Jl(phi) = Jr(-phi): Exp(phi + d) ~= Exp(Jl(phi) d) Exp(phi)."""
    return right_jacobian(-np.asarray(phi, dtype=float))


# ----------------------------------------------------------------- quaternions (x, y, z, w)


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 * q2 of (..., 4) arrays in (x, y, z, w) order."""
    x1, y1, z1, w1 = np.moveaxis(np.asarray(q1, dtype=float), -1, 0)
    x2, y2, z2, w2 = np.moveaxis(np.asarray(q2, dtype=float), -1, 0)
    return np.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion), (x, y, z, w) order."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions with w >= 0 (a canonical sign)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out: np.ndarray = np.where(q[..., 3:4] < 0.0, -q, q)
    return out


def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of rotation vectors (..., 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    half = 0.5 * theta
    small = theta < 1e-6
    ts = np.where(small, 1.0, theta)
    s = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / ts)
    return np.concatenate([phi * s[..., None], np.cos(half)[..., None]], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of quaternions (..., 4); angle in [0, pi]."""
    q = quat_normalize(q)
    v = q[..., :3]
    w = q[..., 3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    ss = np.where(small, 1.0, s)
    scale = np.where(small, 2.0 / np.maximum(w, 1e-300) * (1.0 - s * s / (3.0 * w * w + 1e-300)), angle / ss)
    out: np.ndarray = v * scale[..., None]
    return out


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (normalized first)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), w >= 0, of rotation matrices (..., 3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape == (3, 3):
        return _matrix_to_quat_one(R)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    n = m.shape[0]
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    k = np.argmax(diag, axis=1)
    q = np.empty((n, 4))
    # case w largest
    i = k == 3
    s = np.sqrt(1.0 + tr[i]) * 2.0
    q[i, 3] = 0.25 * s
    q[i, 0] = (m[i, 2, 1] - m[i, 1, 2]) / s
    q[i, 1] = (m[i, 0, 2] - m[i, 2, 0]) / s
    q[i, 2] = (m[i, 1, 0] - m[i, 0, 1]) / s
    i = k == 0
    s = np.sqrt(1.0 + m[i, 0, 0] - m[i, 1, 1] - m[i, 2, 2]) * 2.0
    q[i, 3] = (m[i, 2, 1] - m[i, 1, 2]) / s
    q[i, 0] = 0.25 * s
    q[i, 1] = (m[i, 0, 1] + m[i, 1, 0]) / s
    q[i, 2] = (m[i, 0, 2] + m[i, 2, 0]) / s
    i = k == 1
    s = np.sqrt(1.0 + m[i, 1, 1] - m[i, 0, 0] - m[i, 2, 2]) * 2.0
    q[i, 3] = (m[i, 0, 2] - m[i, 2, 0]) / s
    q[i, 0] = (m[i, 0, 1] + m[i, 1, 0]) / s
    q[i, 1] = 0.25 * s
    q[i, 2] = (m[i, 1, 2] + m[i, 2, 1]) / s
    i = k == 2
    s = np.sqrt(1.0 + m[i, 2, 2] - m[i, 0, 0] - m[i, 1, 1]) * 2.0
    q[i, 3] = (m[i, 1, 0] - m[i, 0, 1]) / s
    q[i, 0] = (m[i, 0, 2] + m[i, 2, 0]) / s
    q[i, 1] = (m[i, 1, 2] + m[i, 2, 1]) / s
    q[i, 2] = 0.25 * s
    return quat_normalize(q).reshape(shape + (4,))


def _matrix_to_quat_one(R: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_quat` of one rotation matrix (3, 3): the same case (the largest of the
    diagonal and the trace) and formulas in scalars."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    diag = [m00, m11, m22, tr]
    k = diag.index(max(diag))
    if k == 3:
        s = math.sqrt(1.0 + tr) * 2.0
        q = [(m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s]
    elif k == 0:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        q = [0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s]
    elif k == 1:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        q = [(m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s]
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        q = [(m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s]
    norm = math.sqrt(sum(v * v for v in q))
    sign = -1.0 if q[3] < 0.0 else 1.0
    return np.array([sign * v / norm for v in q])


def quat_slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical interpolation between unit quaternions (..., 4) at fractions s (...)."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    rel = quat_multiply(quat_conjugate(q0), q1)
    phi = quat_to_rotvec(rel)
    return quat_multiply(q0, rotvec_to_quat(phi * np.asarray(s, dtype=float)[..., None]))


def euler_zyx_to_matrix(roll: np.ndarray | float, pitch: np.ndarray | float, yaw: np.ndarray | float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (rad), shape (..., 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(np.broadcast(roll, pitch, yaw).shape + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def matrix_to_euler_zyx(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) rad of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = np.asarray(R, dtype=float)
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw
