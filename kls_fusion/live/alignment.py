"""In-motion alignment from ANY heading: a closed-form fit of GNSS antenna positions to preintegrated IMU.

Over a window starting at t0 the antenna positions ``a_j`` (map ENU) at times ``t_j``
(s since t0) obey, with the preintegrated IMU from t0 (``dP_j``: double integral of the
rotated specific force in the imu frame at t0, gravity-free; ``dR_j``: rotation imu(t0) ->
imu(t_j)) and the lever arm ``l_gnss`` (imu axes)::

    a_j - g t_j^2 / 2 = c + v0 t_j + R0 u_j,     u_j = dP_j + (dR_j - I) l_gnss,

where ``R0 = R_map_imu(t0)``, ``v0`` the imu velocity at t0 and ``c = p0 + R0 l_gnss``.
Projecting out the affine part (c, v0) by weighted least squares leaves Wahba's problem
``min sum_j w_j |y~_j - R0 u~_j|^2``, solved exactly by an SVD whatever the heading
(no linearization, no initial guess).  Gravity alone fixes roll and pitch; heading needs
a second direction in the projected ``u~``: vehicle accelerations, or the circle the
antenna (and the off-axis imu) describe about the rotating head's axis.

The attitude covariance is the inverse of the Wahba information
``sum_j w_j (|x_j|^2 I - x_j x_j^T)``, ``x_j = R0 u~_j`` (left perturbation, map axes),
scaled by the a-posteriori variance factor when the fit is worse than the stated sigmas.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AlignmentResult:
    """Closed-form alignment at t0.

    R_map_imu (3, 3); p_map_imu, v_map (3,) m, m/s; cov_rot_map (3, 3) rad^2 for a left
    perturbation about map axes (index 2 = heading about up); cov_p, cov_v (3, 3);
    residual_rms m (weighted fit residual of the antenna positions); n_epochs;
    heading_sigma_rad, tilt_sigma_rad: square roots of the covariance diagonal.
    """

    R_map_imu: np.ndarray
    p_map_imu: np.ndarray
    v_map: np.ndarray
    cov_rot_map: np.ndarray
    cov_p: np.ndarray
    cov_v: np.ndarray
    residual_rms: float
    variance_factor: float
    n_epochs: int

    @property
    def heading_sigma_rad(self) -> float:
        return float(np.sqrt(self.cov_rot_map[2, 2]))

    @property
    def tilt_sigma_rad(self) -> float:
        """Roll/pitch sigma given the heading (Schur complement: a poorly known heading about
        a slightly tilted axis must not leak into the tilt figure)."""
        C = self.cov_rot_map
        cond = C[0:2, 0:2] - np.outer(C[0:2, 2], C[2, 0:2]) / C[2, 2]
        return float(np.sqrt(max(cond[0, 0], cond[1, 1], 0.0)))


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def align_in_motion(
    t_s: np.ndarray,
    antenna_map: np.ndarray,
    sigma: np.ndarray,
    dP: np.ndarray,
    dR: np.ndarray,
    l_imu_gnss: np.ndarray,
    g_map: np.ndarray,
) -> AlignmentResult:
    """Solve the alignment (see the module docstring).

    t_s (m,) seconds since t0 (t_s[0] is normally 0); antenna_map (m, 3) ENU m; sigma (m,)
    isotropic 1-sigma of each antenna position (m); dP (m, 3) m and dR (m, 3, 3) the
    preintegration from t0 to each t_j; l_imu_gnss (3,) m; g_map (3,) gravity m/s^2 (ENU,
    about (0, 0, -9.81)).  Needs m >= 4 epochs.
    """
    t = np.asarray(t_s, dtype=float)
    a = np.asarray(antenna_map, dtype=float)
    m = t.shape[0]
    if m < 4:
        raise ValueError(f"alignment needs at least 4 GNSS epochs, got {m}")
    w = 1.0 / np.maximum(np.asarray(sigma, dtype=float), 1e-6) ** 2
    l_g = np.asarray(l_imu_gnss, dtype=float)
    Y = a - 0.5 * np.outer(t * t, g_map)
    U = np.asarray(dP, dtype=float) + np.einsum("nij,j->ni", np.asarray(dR, dtype=float), l_g) - l_g
    X = np.stack([np.ones(m), t], axis=1)
    XtW = X.T * w
    N = XtW @ X
    Ninv = np.linalg.inv(N)
    proj = X @ (Ninv @ XtW)  # (m, m) weighted hat matrix
    Yt = Y - proj @ Y
    Ut = U - proj @ U
    B = (Yt * w[:, None]).T @ Ut
    Us, _, Vt = np.linalg.svd(B)
    d = np.sign(np.linalg.det(Us) * np.linalg.det(Vt))
    R0 = Us @ np.diag([1.0, 1.0, d]) @ Vt
    resid = Yt - Ut @ R0.T
    rss = float(np.sum(w[:, None] * resid * resid))
    dof = max(3 * m - 3 - 6, 1)
    s2 = max(rss / dof, 1.0)
    x = Ut @ R0.T
    info = np.einsum("n,nij->ij", w, np.einsum("ni,ni->n", x, x)[:, None, None] * np.eye(3) - x[:, :, None] * x[:, None, :])
    # information along a direction with no excitation is ~0: keep the inverse finite
    cov_rot = s2 * np.linalg.inv(info + 1e-12 * np.trace(info) * np.eye(3))
    beta = Ninv @ (XtW @ (Y - U @ R0.T))  # (2, 3): c, v0
    c, v0 = beta[0], beta[1]
    cov_beta = s2 * Ninv
    p0 = c - R0 @ l_g
    lever_cov = np.einsum("ij,jk,lk->il", _skew(R0 @ l_g), cov_rot, _skew(R0 @ l_g))
    return AlignmentResult(
        R_map_imu=R0,
        p_map_imu=p0,
        v_map=v0,
        cov_rot_map=0.5 * (cov_rot + cov_rot.T),
        cov_p=cov_beta[0, 0] * np.eye(3) + lever_cov,
        cov_v=cov_beta[1, 1] * np.eye(3),
        residual_rms=float(np.sqrt(np.mean(np.sum(resid * resid, axis=1)))),
        variance_factor=s2,
        n_epochs=m,
    )
