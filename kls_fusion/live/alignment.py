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

IMU errors in the window (:func:`align_with_imu_errors`): an automotive-grade gyro's
turn-on bias (0.5 deg/s) tilts the preintegrated gravity by g b t^3 / 6, metres within
10 s, and no fit of attitude alone explains that track.  There the preintegration is
linear in k error parameters theta (accelerometer bias, gyro bias, gyro-z scale error),
``dP_j(theta) = dP_j + P_j theta`` and ``dR_j(theta) = dR_j Exp(A_j theta)`` (Jacobians
composed over the window), so ``u_j(theta) = u_j + (P_j - dR_j [l]x A_j) theta``;
theta has the prior N(prior_mean, diag(prior_sigma^2)) (mean zero unless given).  The joint least squares over (R0, c, v0,
theta) is solved by Gauss-Newton from the closed form, each iteration re-solving Wahba's
problem for the current theta; the covariance of the attitude then includes what the
IMU errors leave unknown (no separate drift allowance), and theta with its covariance is
the smoother's starting bias.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.inertial.alignment import wahba
from kls_fusion.geometry import so3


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
    theta: np.ndarray | None = None  # (k,) IMU error parameters (align_with_imu_errors)
    cov_full: np.ndarray | None = None  # (9 + k, 9 + k): rot (map), c, v0, theta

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
    R0, _ = wahba(Yt, Ut, w)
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
    lever_cov = np.einsum("ij,jk,lk->il", so3.hat(R0 @ l_g), cov_rot, so3.hat(R0 @ l_g))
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


def align_with_imu_errors(
    t_s: np.ndarray,
    antenna_map: np.ndarray,
    sigma: np.ndarray,
    dP: np.ndarray,
    dR: np.ndarray,
    P_theta: np.ndarray,
    A_theta: np.ndarray,
    prior_sigma: np.ndarray,
    l_imu_gnss: np.ndarray,
    g_map: np.ndarray,
    *,
    theta_hat: np.ndarray | None = None,
    prior_mean: np.ndarray | None = None,
    iterations: int = 12,
) -> AlignmentResult:
    """Alignment with k IMU error parameters (see the module docstring).

    As :func:`align_in_motion`, plus P_theta (m, 3, k) m per unit of theta and A_theta
    (m, 3, k) rad per unit of theta (right perturbation of dR_j, imu axes at t_j), and
    prior_sigma (k,) > 0.  ``theta_hat`` (k,): the IMU errors already removed from dP, dR
    (a relinearization; the prior stays on the total).  ``prior_mean`` (k,): the prior's mean (None:
    zero; e.g. the gyro bias ``kls-fusion calibrate`` wrote, imu.gyro.bias_prior).  Returns the attitude, position and
    velocity at t0 with the estimated total theta and the joint covariance ``cov_full``
    (rot map, c, v0, theta).
    """
    t = np.asarray(t_s, dtype=float)
    a = np.asarray(antenna_map, dtype=float)
    m = t.shape[0]
    if m < 4:
        raise ValueError(f"alignment needs at least 4 GNSS epochs, got {m}")
    sw = 1.0 / np.maximum(np.asarray(sigma, dtype=float), 1e-6)
    w = sw * sw
    l_g = np.asarray(l_imu_gnss, dtype=float)
    dR = np.asarray(dR, dtype=float)
    Y = a - 0.5 * np.outer(t * t, g_map)
    U0 = np.asarray(dP, dtype=float) + np.einsum("nij,j->ni", dR, l_g) - l_g
    # u_j(theta) = U0_j + C_j theta
    C = np.asarray(P_theta, dtype=float) - np.einsum("nij,jk,nkl->nil", dR, so3.hat(l_g),
                                                     np.asarray(A_theta, dtype=float))
    k = C.shape[2]
    ps = np.asarray(prior_sigma, dtype=float)
    X = np.stack([np.ones(m), t], axis=1)
    XtW = X.T * w
    proj = X @ (np.linalg.inv(XtW @ X) @ XtW)
    th0 = np.zeros(k) if theta_hat is None else np.asarray(theta_hat, dtype=float)
    pm = np.zeros(k) if prior_mean is None else np.asarray(prior_mean, dtype=float)
    theta = np.zeros(k)  # the increment over th0
    n_par = 9 + k
    prior_info = np.zeros((n_par, n_par))
    prior_info[9:, 9:] = np.diag(1.0 / ps**2)

    def linearize(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R0, c, v0, residual (m, 3) m, whitened Jacobian (3 m, n_par)) at the increment theta: the
        rotation by Wahba's problem on the detrended points, c and v0 by weighted least squares."""
        U = U0 + C @ theta
        R0 = wahba(Y - proj @ Y, U - proj @ U, w)[0]
        beta = np.linalg.solve(XtW @ X, XtW @ (Y - U @ R0.T))
        c, v0 = beta[0], beta[1]
        x = U @ R0.T
        J = np.zeros((m, 3, n_par))
        J[:, :, 0:3] = so3.hat(x) * sw[:, None, None]
        J[:, :, 3:6] = -np.eye(3) * sw[:, None, None]
        J[:, :, 6:9] = -np.eye(3) * (sw * t)[:, None, None]
        J[:, :, 9:] = -np.einsum("ij,njk->nik", R0, C) * sw[:, None, None]
        return R0, c, v0, Y - c - np.outer(t, v0) - x, J.reshape(3 * m, n_par)

    def regularized(H: np.ndarray) -> np.ndarray:
        return H + 1e-12 * np.trace(H) / n_par * np.eye(n_par)

    for _ in range(iterations):
        _, _, _, resid, Jm = linearize(theta)
        H = Jm.T @ Jm + prior_info
        gvec = Jm.T @ (resid * sw[:, None]).reshape(-1)
        gvec[9:] += (th0 + theta - pm) / ps**2
        dx = -np.linalg.solve(regularized(H), gvec)
        theta = theta + dx[9:]
        if np.all(np.abs(dx[9:]) < 1e-6 * ps) and np.linalg.norm(dx[0:3]) < 1e-9:
            break
    R0, c, v0, resid, Jm = linearize(theta)
    rss = float(np.sum(w[:, None] * resid * resid) + np.sum(((th0 + theta - pm) / ps) ** 2))
    dof = max(3 * m - 9, 1)
    s2 = max(rss / dof, 1.0)
    cov = s2 * np.linalg.inv(regularized(Jm.T @ Jm + prior_info))
    cov = 0.5 * (cov + cov.T)
    # p0 = c - R0 l: d p0 = d c + [R0 l]x d phi
    L = so3.hat(R0 @ l_g)
    T = np.zeros((3, n_par))
    T[:, 3:6] = np.eye(3)
    T[:, 0:3] = L
    return AlignmentResult(
        R_map_imu=R0,
        p_map_imu=c - R0 @ l_g,
        v_map=v0,
        cov_rot_map=cov[0:3, 0:3].copy(),
        cov_p=T @ cov @ T.T,
        cov_v=cov[6:9, 6:9].copy(),
        residual_rms=float(np.sqrt(np.mean(np.sum(resid * resid, axis=1)))),
        variance_factor=s2,
        n_epochs=m,
        theta=th0 + theta,
        cov_full=cov,
    )
