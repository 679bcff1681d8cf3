"""The vehicle constraint point from a trajectory: where the non-holonomic constraint holds.

A wheeled vehicle does not slide sideways or lift off: some point P fixed to it (the rear-axle centre of
a car) moves along the vehicle's x axis only.  With the base frame's pose (R_map_base, velocity v of its
origin in map) and its angular rate omega (base axes), the velocity of P in base axes is

    u(P) = R_map_base^T v + omega x P,

and the constraint is u_y = u_z = 0, linear in P: per sample the two rows

    y:  omega_z P_x - omega_x P_z = -(R^T v)_y
    z:  omega_x P_y - omega_y P_x = -(R^T v)_z

Yaw rate in turns and pitch rate determine P_x (the lateral slip and the vertical motion of a point
ahead of the axle), roll rate P_y and P_z; a straight level drive leaves P_x undetermined, which the
covariance shows.

The same rows carry the base frame's misalignment against the vehicle: if the frame in which the
vehicle moves along x is ``R_map_base Rz(-yaw) Ry(pitch)`` (``yaw``: the correction of the encoder
zero offset, ``R_base_imu = Rz(encoder + offset + yaw)``; ``pitch``: the mount's pitch on the vehicle),
then ``u_y + yaw u_x = 0`` and ``u_z + pitch u_x = 0`` to first order, so both are fitted with P
(Gauss-Newton: the rotation found is applied and the rows rebuilt).  Forward motion determines them.  Samples below a
minimum speed are left out (the constraint says nothing at rest).  The fit is iteratively reweighted
(Huber on the whitened residuals: bumps, slip), its 1-sigma scaled by the residuals' scatter.
:func:`check_vehicle_point` compares a configured point with the fit and names the better value when
the configured one does not fit (``live.nhc.point_base``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.types import PASS, WARN, Check


@dataclass(frozen=True)
class VehiclePointFit:
    """point: (3,) m in base axes; sigma: (3,) m (inf where the drive does not determine a component);
    rms: lateral/vertical velocity residual RMS at the fit (m/s); n: samples used; yaw / pitch: the base
    frame's misalignment (rad; 0 with sigma inf when not estimated), with yaw_sigma / pitch_sigma."""

    point: np.ndarray
    sigma: np.ndarray
    covariance: np.ndarray
    rms: float
    n: int
    yaw: float = 0.0
    yaw_sigma: float = float("inf")
    pitch: float = 0.0
    pitch_sigma: float = float("inf")

    def residual_rms(self, rows: tuple[np.ndarray, np.ndarray], point: np.ndarray) -> float:
        A, b = rows
        r = A[:, :3] @ np.asarray(point, dtype=float) - b
        return float(np.sqrt(np.mean(r**2))) if r.size else float("nan")


def constraint_rows(R_map_base: np.ndarray, v_map: np.ndarray, omega_base: np.ndarray, *,
                    min_speed: float = 2.0, misalignment: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(A (2m, 3), b (2m,)) of ``A P = b`` over the samples faster than ``min_speed`` (m/s); with
    ``misalignment`` A has two more columns, for (dyaw, dpitch) (module docstring)."""
    R = np.asarray(R_map_base, dtype=float)
    v = np.asarray(v_map, dtype=float)
    w = np.asarray(omega_base, dtype=float)
    u = np.einsum("nji,nj->ni", R, v)  # base-origin velocity in base axes
    keep = np.linalg.norm(v, axis=1) >= min_speed
    u, w = u[keep], w[keep]
    m = len(u)
    A = np.zeros((2 * m, 5 if misalignment else 3))
    # (omega x P)_y = omega_z P_x - omega_x P_z ; (omega x P)_z = omega_x P_y - omega_y P_x
    A[0::2, 0], A[0::2, 2] = w[:, 2], -w[:, 0]
    A[1::2, 0], A[1::2, 1] = -w[:, 1], w[:, 0]
    if misalignment:
        A[0::2, 3] = u[:, 0]
        A[1::2, 4] = u[:, 0]
    b = np.empty(2 * m)
    b[0::2], b[1::2] = -u[:, 1], -u[:, 2]
    return A, b


def _robust_solve(A: np.ndarray, b: np.ndarray, *, huber_k: float, iterations: int, max_sigma: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, cov, free) of the Huber-IRLS fit of ``A x = b``; unknowns whose 1-sigma exceeds ``max_sigma``
    (per unknown) or that no row reaches are held at 0 (free False)."""
    k = A.shape[1]
    # an unknown no sample reaches (an all-zero column) is not determined at all
    free = np.sqrt(np.mean(A**2, axis=0)) > 1e-6
    wts = np.ones(len(b))
    x = np.zeros(k)
    cov = np.zeros((k, k))
    for _ in range(iterations):
        Af = A[:, free] * wts[:, None]
        N = Af.T @ A[:, free]
        x = np.zeros(k)
        x[free] = np.linalg.lstsq(N, Af.T @ b, rcond=None)[0]
        r = A @ x - b
        s = float(1.4826 * np.median(np.abs(r))) or 1e-9
        z = np.abs(r) / s
        wts = np.where(z <= huber_k, 1.0, huber_k / np.maximum(z, 1e-12))
        sig2 = float(np.sum(wts * r**2) / max(len(r) - int(free.sum()), 1))
        cov = np.zeros((k, k))
        cov[np.ix_(free, free)] = np.linalg.pinv(N) * sig2
        weak = free & (np.sqrt(np.diag(cov)) > max_sigma)
        if weak.any():
            free &= ~weak
            wts = np.ones(len(b))
    return x, cov, free


def fit_vehicle_point(R_map_base: np.ndarray, v_map: np.ndarray, omega_base: np.ndarray, *,
                      min_speed: float = 2.0, huber_k: float = 1.5, iterations: int = 8,
                      max_sigma: float = 0.5, misalignment: bool = False,
                      max_angle_sigma: float = 0.01) -> VehiclePointFit:
    """Least-squares P (and with ``misalignment`` the base frame's yaw / pitch against the vehicle) from
    the constraint rows (module docstring); components whose 1-sigma exceeds ``max_sigma`` (m) or
    ``max_angle_sigma`` (rad) are reported with sigma inf (not determined by this drive) and held at 0."""
    R = np.asarray(R_map_base, dtype=float)
    k = 5 if misalignment else 3
    limits = np.array([max_sigma] * 3 + [max_angle_sigma] * (k - 3))
    yaw = pitch = 0.0
    x = np.zeros(k)
    cov = np.zeros((k, k))
    free = np.zeros(k, dtype=bool)
    A = np.zeros((0, k))
    b = np.zeros(0)
    for _ in range(3 if misalignment else 1):
        # the base frame turned by the misalignment found so far: C = Rz(-yaw) Ry(pitch), rates in its axes
        C = so3.exp(np.array([0.0, 0.0, -yaw])) @ so3.exp(np.array([0.0, pitch, 0.0]))
        A, b = constraint_rows(R @ C, v_map, np.asarray(omega_base, dtype=float) @ C, min_speed=min_speed,
                               misalignment=misalignment)
        if len(b) < 20:
            inf = np.full(3, np.inf)
            return VehiclePointFit(np.zeros(3), inf, np.diag(inf), float("nan"), len(b) // 2)
        x, cov, free = _robust_solve(A, b, huber_k=huber_k, iterations=iterations, max_sigma=limits)
        if not misalignment:
            break
        yaw, pitch = yaw + x[3], pitch + x[4]
    sig = np.where(free, np.sqrt(np.maximum(np.diag(cov), 0.0)), np.inf)
    r = A @ x - b
    P = x[:3]
    out = VehiclePointFit(P, sig[:3], cov[:3, :3], float(np.sqrt(np.mean(r**2))), len(b) // 2)
    if misalignment:
        out = VehiclePointFit(P, sig[:3], cov[:3, :3], out.rms, out.n, yaw=float(yaw) if free[3] else 0.0,
                              yaw_sigma=float(sig[3]), pitch=float(pitch) if free[4] else 0.0,
                              pitch_sigma=float(sig[4]))
    return out


def check_vehicle_point(configured: np.ndarray, fit: VehiclePointFit, rows: tuple[np.ndarray, np.ndarray], *,
                        key: str = "live.nhc.point_base", n_sigma: float = 3.0, min_gain: float = 1.2) -> Check:
    """Pass when the configured point agrees with the fit (within ``n_sigma`` on every determined
    component) or fits the velocities about as well (RMS within ``min_gain``); else a warning naming the
    better value."""
    c = np.asarray(configured, dtype=float)
    name = "vehicle_point"
    if fit.n < 10 or not np.isfinite(fit.sigma).any():
        return Check(name, PASS, f"{key}: the drive does not determine the vehicle point (too few fast samples or"
                     " no turns); the configured value is kept unchecked")
    det = np.isfinite(fit.sigma)
    est = np.where(det, fit.point, c)
    off = np.abs(c - est)[det] / np.maximum(fit.sigma[det], 1e-6)
    rms_cfg = fit.residual_rms(rows, c)
    rms_fit = fit.residual_rms(rows, est)
    text = ", ".join(f"{v:.2f}" if d else "?" for v, d in zip(fit.point, det))
    if off.max() <= n_sigma or rms_cfg <= min_gain * rms_fit:
        return Check(name, PASS, f"{key} {list(np.round(c, 3))} fits the drive (estimate [{text}] m, lateral/"
                     f"vertical velocity RMS {rms_cfg:.3f} m/s)", float(off.max()), n_sigma)
    return Check(name, WARN, f"{key} {list(np.round(c, 3))} does not fit this vehicle: the drive puts the "
                 f"constraint point at [{text}] m (base axes; ? = not determined), velocity residual RMS "
                 f"{rms_fit:.3f} m/s against {rms_cfg:.3f} m/s with the configured point; set {key} to the "
                 "estimate", float(off.max()), n_sigma)
