"""Initial alignment of the IMU without a user-given heading (pure functions, no filter).

The pieces used by :func:`kls_fusion.estimation.inertial.kalman.kalman_initialise`:

1. :func:`relative_rotations` integrates the gyro over the first seconds: ``R_imu0_imu(t)``
   (Earth rate neglected: 7e-5 rad/s over 10 s is below the tilt accuracy sought here).
2. :func:`detect_static`: the start is static when the gyro-compensated specific force
   ``c(t) = R_imu0_imu(t) f(t)`` (constant in imu0 axes for a platform at rest, whether or not
   the head turns) has an RMS deviation below ``accel_std`` over at least ``min_duration_s``,
   its mean has the magnitude of gravity, and the GNSS antenna stays within its lever-arm
   circle (+ ``gnss_tolerance``).  Roll/pitch then come from the mean of ``c``
   (:func:`tilt_from_gravity`).
3. Otherwise :func:`position_match`: in-motion alignment from the GNSS track and the
   double-integrated IMU.  With ``s(t) = double integral of R_imu0_imu f`` (imu0 axes) and
   ``u_k = s(t_k) + R_imu0_imu(t_k) l_g``, the antenna obeys
   ``p_ant(t_k) - g tau_k^2 / 2 = p0 + v0 tau_k + R_map_imu0 u_k``.  Removing the best linear
   trend from both sides (the same linear operator) leaves ``Y_k = R_map_imu0 U_k``: an
   orthogonal Procrustes (Wahba) problem solved in closed form by an SVD.  Gravity fixes
   roll/pitch; horizontal accelerations and the antenna circling on a turning head fix the
   heading (its sigma is estimated from the residuals; without either it is unobservable).
   The static case uses the same solver on the lever-arm circle plus the gravity direction.
4. :func:`heading_hypotheses` spreads a bank of headings around the coarse one; the filter
   bank scores them by GNSS innovations (:func:`hypothesis_score`) and
   :func:`select_hypothesis` picks the best.

Frames: ``R_map_imu0`` rotates imu axes at the first sample into map ENU; yaw is the ZYX
Euler yaw (:func:`kls_fusion.geometry.so3.matrix_to_euler_zyx`).  Times are float64 seconds.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.inertial.strapdown import correct_imu, cumulative_rotation_product, rotation_increments
from kls_fusion.geometry import so3

__all__ = [
    "CoarseAlignment",
    "relative_rotations",
    "double_integral",
    "detect_static",
    "tilt_from_gravity",
    "wahba",
    "detrend",
    "position_match",
    "static_match",
    "fit_initial_pv",
    "with_yaw",
    "yaw_of",
    "heading_hypotheses",
    "hypothesis_score",
    "select_hypothesis",
]

NIS_CAP = 100.0  # per-epoch cap of the normalized innovation in a hypothesis score
UNOBSERVABLE_HEADING_SIGMA = np.radians(45.0)  # coarse heading sigma above which it is reported as pi


@dataclass(frozen=True, eq=False)
class CoarseAlignment:
    """A closed-form initial attitude (and position/velocity) at the first sample.

    R_map_imu (3, 3); p_map, v_map (3,) imu position (m) and velocity (m/s) in map;
    static: whether the start was detected static; static_duration_s: its length;
    tilt_sigma, heading_sigma: rad, 1-sigma estimates (heading_sigma = pi when unobservable);
    singular_values (3,) of the Procrustes problem; n_epochs used.
    """

    R_map_imu: np.ndarray
    p_map: np.ndarray
    v_map: np.ndarray
    static: bool
    static_duration_s: float
    tilt_sigma: float
    heading_sigma: float
    singular_values: np.ndarray
    n_epochs: int

    @property
    def method(self) -> str:
        return "static" if self.static else "in_motion"


def relative_rotations(t: np.ndarray, gyro: np.ndarray, gyro_bias: np.ndarray | None = None) -> np.ndarray:
    """R_imu0_imu(t_j) (m, 3, 3) from rates gyro (m, 3) rad/s at times t (m,) s; Earth rate neglected."""
    omega, _ = correct_imu(gyro, gyro, np.zeros(3) if gyro_bias is None else gyro_bias, np.zeros(3))
    dR = so3.exp(rotation_increments(omega, np.diff(t)))
    return np.concatenate([np.eye(3)[None], cumulative_rotation_product(dR)], axis=0)


def double_integral(t: np.ndarray, c: np.ndarray) -> np.ndarray:
    """s(t_j) (m, 3): double integral from t_0 of c (m, 3), linear between samples, s(0) = s'(0) = 0."""
    dt = np.diff(t)[:, None]
    dv = 0.5 * (c[:-1] + c[1:]) * dt
    v = np.concatenate([np.zeros((1, 3)), np.cumsum(dv, axis=0)])
    ds = v[:-1] * dt + (2.0 * c[:-1] + c[1:]) * dt * dt / 6.0
    return np.concatenate([np.zeros((1, 3)), np.cumsum(ds, axis=0)])


def detect_static(
    t: np.ndarray,
    c: np.ndarray,
    g_norm: float,
    *,
    accel_std: float,
    min_duration_s: float = 1.0,
    antenna_t: np.ndarray | None = None,
    antenna_enu: np.ndarray | None = None,
    lever_h: float = 0.0,
    gnss_tolerance: float = 0.1,
) -> int:
    """Number of leading samples that are static (0 when the start is not static).

    t (m,) s; c (m, 3) gyro-compensated specific force in imu0 axes (m/s^2); g_norm local
    gravity (m/s^2).  The longest prefix whose RMS deviation of c from its mean is below
    accel_std and whose mean magnitude is within 3 accel_std of g_norm, of at least
    min_duration_s, with every antenna position (antenna_t (k,) s, antenna_enu (k, 3) m)
    inside it within lever_h + gnss_tolerance of their mean.
    """
    m = c.shape[0]
    if m < 2:
        return 0
    k = np.arange(1, m + 1)[:, None]
    mean = np.cumsum(c, axis=0) / k
    var = np.sum(np.cumsum(c * c, axis=0) / k - mean * mean, axis=1)
    ok = (np.sqrt(np.maximum(var, 0.0)) < accel_std) & (np.abs(np.linalg.norm(mean, axis=1) - g_norm) < 3 * accel_std)
    ok &= (t - t[0]) >= min_duration_s
    idx = np.flatnonzero(ok)
    while idx.size:
        n = int(idx[-1]) + 1
        if antenna_t is None or antenna_enu is None:
            return n
        inside = antenna_t <= t[n - 1]
        pts = antenna_enu[inside]
        if pts.shape[0] < 2:
            return n
        spread = np.linalg.norm(pts - pts.mean(axis=0), axis=1).max()
        if spread <= lever_h + gnss_tolerance:
            return n
        # the platform moved within this prefix: try the prefixes that end before the first far epoch
        far = np.flatnonzero(np.linalg.norm(pts - pts.mean(axis=0), axis=1) > lever_h + gnss_tolerance)
        t_cut = antenna_t[inside][far[0]]
        idx = idx[t[idx] < t_cut]
    return 0


def tilt_from_gravity(c_mean: np.ndarray) -> np.ndarray:
    """R_map_imu (3, 3) with zero yaw whose up axis in imu coordinates is c_mean/|c_mean|.

    A level platform at rest measures f = R^T [0, 0, +g] (REP-145), the third row of R times g.
    """
    u = np.asarray(c_mean, dtype=float) / np.linalg.norm(c_mean)
    roll = np.arctan2(u[1], u[2])
    pitch = np.arctan2(-u[0], np.hypot(u[1], u[2]))
    return so3.euler_zyx_to_matrix(roll, pitch, 0.0)


def wahba(Y: np.ndarray, U: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R (3, 3) minimizing sum_k w_k |Y_k - R U_k|^2, and the singular values (3,).

    Y, U (k, 3); the SVD of B = sum w Y U^T with the determinant fixed to +1 (Markley).
    """
    w = np.ones(Y.shape[0]) if w is None else np.asarray(w, dtype=float)
    B = (Y * w[:, None]).T @ U
    Us, s, Vt = np.linalg.svd(B)
    d = np.sign(np.linalg.det(Us) * np.linalg.det(Vt))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    return Us @ D @ Vt, s


def detrend(tau: np.ndarray, X: np.ndarray, degree: int = 1) -> np.ndarray:
    """Residuals (k, d) of X (k, d) after a least-squares polynomial in tau (k,) of ``degree``."""
    A = np.vander(np.asarray(tau, dtype=float), degree + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(A, X, rcond=None)
    out: np.ndarray = X - A @ coef
    return out


def _heading_sigma(Y: np.ndarray, U: np.ndarray, R: np.ndarray, dof: int) -> tuple[float, float]:
    """(heading sigma, residual sigma): residual RMS over the horizontal lever of the fitted points."""
    RU = U @ R.T
    res = Y - RU
    k = Y.shape[0]
    sigma = float(np.sqrt(np.sum(res * res) / max(3 * k - dof, 1)))
    lever2 = float(np.sum(RU[:, :2] ** 2))
    if lever2 <= 0.0:
        return float(np.pi), sigma
    return float(min(np.pi, sigma / np.sqrt(lever2))), sigma


def position_match(
    tau_imu: np.ndarray,
    R_imu0_imu: np.ndarray,
    f: np.ndarray,
    tau_gnss: np.ndarray,
    enu: np.ndarray,
    l_imu_gnss: np.ndarray,
    g_map: np.ndarray,
) -> CoarseAlignment:
    """In-motion alignment by matching the double-integrated IMU to the GNSS track (module doc, 3).

    tau_imu (m,) s since the first sample; R_imu0_imu (m, 3, 3); f (m, 3) specific force
    (imu axes, bias-corrected as far as known); tau_gnss (k,) s within [0, tau_imu[-1]];
    enu (k, 3) antenna positions (map); l_imu_gnss (3,) lever arm (imu axes); g_map (3,)
    gravity at the start (m/s^2).  Needs k >= 4 epochs.
    """
    c = np.einsum("mij,mj->mi", R_imu0_imu, f)
    s = double_integral(tau_imu, c)
    idx = np.clip(np.searchsorted(tau_imu, tau_gnss), 1, tau_imu.shape[0] - 1)
    frac = (tau_gnss - tau_imu[idx - 1]) / (tau_imu[idx] - tau_imu[idx - 1])
    s_k = s[idx - 1] + frac[:, None] * (s[idx] - s[idx - 1])
    near = np.where(frac < 0.5, idx - 1, idx)
    u = s_k + R_imu0_imu[near] @ np.asarray(l_imu_gnss, dtype=float)
    y = enu - 0.5 * np.outer(tau_gnss**2, g_map)
    Y = detrend(tau_gnss, y)
    U = detrend(tau_gnss, u)
    R, sv = wahba(Y, U)
    A = np.vander(tau_gnss, 2, increasing=True)
    coef, *_ = np.linalg.lstsq(A, y - u @ R.T, rcond=None)
    heading_sigma, sigma = _heading_sigma(Y, U, R, dof=9)
    # tilt: residual over the vertical lever arm of the fitted points (gravity's quadratic)
    vert = float(np.sqrt(np.sum((U @ R.T)[:, 2] ** 2)))
    tilt_sigma = float(min(np.pi, sigma / vert)) if vert > 0 else float(np.pi)
    return CoarseAlignment(
        R_map_imu=R,
        p_map=coef[0],
        v_map=coef[1],
        static=False,
        static_duration_s=0.0,
        tilt_sigma=tilt_sigma,
        heading_sigma=heading_sigma,
        singular_values=sv,
        n_epochs=int(tau_gnss.shape[0]),
    )


def static_match(
    c_mean: np.ndarray,
    R_imu0_imu_at_gnss: np.ndarray,
    enu: np.ndarray,
    l_imu_gnss: np.ndarray,
    static_duration_s: float,
    tilt_sigma: float,
) -> CoarseAlignment:
    """Static start: tilt from gravity; heading from the antenna circle if the head turns.

    c_mean (3,) mean gyro-compensated specific force (imu0 axes); R_imu0_imu_at_gnss (k, 3, 3)
    head rotations at the k antenna epochs enu (k, 3) of the static span.  The Procrustes
    problem pairs the lever-arm circle (means removed) with a heavily weighted gravity pair,
    so the result keeps the gravity tilt and takes the heading from the circle when it has one.
    """
    R_tilt = tilt_from_gravity(c_mean)
    k = enu.shape[0]
    if k >= 3:
        U = R_imu0_imu_at_gnss @ np.asarray(l_imu_gnss, dtype=float)
        Uc = U - U.mean(axis=0)
        Yc = enu - enu.mean(axis=0)
        up_imu = R_tilt.T @ np.array([0.0, 0.0, 1.0])
        wg = 1e6 * (float(np.sum(Uc * Uc)) + 1e-12)
        Y = np.vstack([Yc, [[0.0, 0.0, 1.0]]])
        Uw = np.vstack([Uc, up_imu[None]])
        w = np.concatenate([np.ones(k), [wg]])
        R, sv = wahba(Y, Uw, w)
        heading_sigma, _ = _heading_sigma(Yc, Uc, R, dof=4)
        if not np.isfinite(heading_sigma) or heading_sigma > UNOBSERVABLE_HEADING_SIGMA:
            R, heading_sigma = R_tilt, float(np.pi)  # no circle: keep yaw 0, say so
        p0 = enu.mean(axis=0) - R @ U.mean(axis=0)
    else:
        R, sv, heading_sigma = R_tilt, np.zeros(3), float(np.pi)
        p0 = enu.mean(axis=0) - R_tilt @ np.asarray(l_imu_gnss, dtype=float) if k else np.zeros(3)
    return CoarseAlignment(
        R_map_imu=R,
        p_map=p0,
        v_map=np.zeros(3),
        static=True,
        static_duration_s=float(static_duration_s),
        tilt_sigma=float(tilt_sigma),
        heading_sigma=float(heading_sigma),
        singular_values=sv,
        n_epochs=int(k),
    )


def fit_initial_pv(
    R_map_imu0: np.ndarray,
    tau: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    static: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial imu position and velocity (H, 3) for each attitude hypothesis R_map_imu0 (H, 3, 3).

    Least squares of ``y_k - R u_k = p0 + v0 tau_k`` (static: v0 = 0) over k epochs;
    tau (k,) s; y (k, 3) antenna positions minus g tau^2/2 (map); u (k, 3) double-integrated
    specific force plus rotated lever arm (imu0 axes), as in :func:`position_match`.
    """
    r = y[None, :, :] - np.einsum("hij,kj->hki", R_map_imu0, u)  # (H, k, 3)
    H = R_map_imu0.shape[0]
    if static or tau.shape[0] < 2 or np.ptp(tau) < 1e-3:
        return r.mean(axis=1), np.zeros((H, 3))
    A = np.vander(tau, 2, increasing=True)
    pinv = np.linalg.pinv(A)  # (2, k)
    coef = np.einsum("ck,hkd->hcd", pinv, r)
    return coef[:, 0], coef[:, 1]


def yaw_of(R: np.ndarray) -> np.ndarray:
    """ZYX yaw (rad) of rotations R (..., 3, 3)."""
    return so3.matrix_to_euler_zyx(R)[2]


def with_yaw(R: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3): R turned about the map vertical so that its ZYX yaw is ``yaw`` (...).

    ``Rz(yaw - yaw(R)) R`` keeps roll and pitch (left rotation about z changes only the yaw).
    """
    d = np.asarray(yaw, dtype=float) - yaw_of(R)
    z = np.zeros_like(d)
    out: np.ndarray = so3.euler_zyx_to_matrix(z, z, d) @ R
    return out


def heading_hypotheses(yaw0: float, n: int) -> np.ndarray:
    """n headings (rad) evenly spaced over the circle, the first one at yaw0, wrapped to (-pi, pi]."""
    y = yaw0 + 2.0 * np.pi * np.arange(n) / max(n, 1)
    out: np.ndarray = np.angle(np.exp(1j * y))
    return out


def hypothesis_score(nis: np.ndarray, logdet_s: np.ndarray, cap: float = NIS_CAP) -> np.ndarray:
    """Negative log-likelihood increments (...) of GNSS innovations: min(NIS, cap) + log det S.

    The cap bounds the influence of a single outlier on the score of the right hypothesis.
    """
    out: np.ndarray = np.minimum(nis, cap) + logdet_s
    return out


def select_hypothesis(yaws: np.ndarray, scores: np.ndarray, exclusion: float) -> tuple[int, float]:
    """Best hypothesis (lowest score) and its margin to the best one at least ``exclusion`` rad away.

    A margin of several units means the likelihood ratio clearly favours the chosen heading;
    inf when every other hypothesis is within ``exclusion``.
    """
    best = int(np.argmin(scores))
    d = np.abs(np.angle(np.exp(1j * (yaws - yaws[best]))))
    others = scores[d >= exclusion]
    margin = float(others.min() - scores[best]) if others.size else float("inf")
    return best, margin
