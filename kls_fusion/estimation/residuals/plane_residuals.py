"""Plane constraints (MATH.md "Planes", eqs. 2.5 and 2.6): residuals and analytic Jacobian blocks.

Per correspondence (feature i observed in the scanner frame at time t, object plane j):

    c~ = R (M c_s + l + K_c dm) + p,   n~ = R (M n_s + K_n dm)   (eq. 2.6, R = R_map_imu(t), p = p_map_imu(t))
    n  = Exp(alpha k1_0 + beta k2_0) n0,   c = c0 + d n0,   (k1, k2) rotated alike
    r_d = (c - c~) . n,   r_1 = n~ . k1,   r_2 = n~ . k2      (eq. 2.5)

``K = [K_c; K_n]`` (6 x 9) is the feature's sensitivity beyond the rigid model
(:mod:`kls_fusion.lidar.mount_sensitivity`; K = 0 is the rigid model of eq. 2.6) and ``dm``
the departure from the state the feature was extracted with.  The mount's departure moves the
points as a body-fixed change (it turns with the head); the trajectory's departure is smooth in
the map frame over a patch's 0.1-0.3 s sweep: a rotation ``phi`` (``R = Exp(phi) R_0``) turns
point i about its own imu position ``p_i``, i.e. rigidly about ``p_t`` (the rigid model's
response) plus a shear ``-phi x (p_i - p_t) = -(phi x v)(t_i - t)``, and a velocity change shears
the patch along its acquisition time.  So

    dm = (l - l_0, Log(M_0^T M), v - v_0 + v x phi)      (v: the trajectory's map velocity at t)

A rotation of the whole scene (trajectory, its positions and the planes) leaves every residual
unchanged, as it must: phi = Q, v - v_0 = Q v_0 - v_0 = phi x v_0.  (Mapping the trajectory's
rotation onto a body-fixed mount change instead -- exact only about the head axis -- broke that
invariance: the 60 s foot run turned its whole scene by 0.18 deg against the GNSS.)

Jacobian blocks (m, 3, 3), rows (r_d, r_1, r_2), w.r.t.

* ``J_rot``: a RIGHT (body) perturbation of the rotation at the feature time, R Exp(dtheta);
* ``J_pos``: the position p;
* ``J_vel``: the velocity v (zero without sensitivity terms);
* ``J_lever``: the scanner lever arm l (imu axes);
* ``J_boresight``: a right perturbation of the boresight, M Exp(db);
* ``J_plane``: the plane parameters (d, alpha, beta) (additive).

The trajectory estimator chains ``J_rot``/``J_pos`` with its spline Jacobians.  Whitening
(:func:`plane_whitening`) uses the feature's covariance from MATH.md: var(r_d) = l3/N +
sigma_fp^2 and the normal covariance l3/N (e1 e1^T/l1 + e2 e2^T/l2) projected on (k1, k2)
(2x2, correlated in general); the whitening matrix is evaluated at the current state and
held constant within an iteration, as usual for Gauss-Newton weights.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError, EstimationError
from kls_fusion.geometry import so3
from kls_fusion.lidar.correspondences import PlaneAssociation
from kls_fusion.lidar.features import PlaneFeatures

_TILT_VAR_FLOOR = 1e-12  # rad^2
_SIGMA_D_FLOOR = 1e-5  # m


@dataclass(frozen=True, eq=False)
class PlaneRows:
    """Per-correspondence inputs gathered from features and their association (K rows).

    t_ns: (K,) int64 feature times (evaluate the trajectory there); c_scanner, n_scanner:
    (K, 3); sigma_d: (K,) m; cov_n_scanner: (K, 3, 3) normal covariance, scanner frame;
    feature, plane: (K,) int64 indices; c0, n0, k1_0, k2_0: (K, 3) the rows' object planes;
    sensitivity (K, 6, 9), M_extraction (K, 3, 3), l_extraction (K, 3), R_extraction (K, 3, 3),
    v_extraction (K, 3): the features' sensitivity, extraction mount and extraction trajectory
    rotation and velocity (``PlaneFeatures``).
    """

    t_ns: np.ndarray
    c_scanner: np.ndarray
    n_scanner: np.ndarray
    sigma_d: np.ndarray
    cov_n_scanner: np.ndarray
    feature: np.ndarray
    plane: np.ndarray
    c0: np.ndarray
    n0: np.ndarray
    k1_0: np.ndarray
    k2_0: np.ndarray
    sensitivity: np.ndarray | None = None
    M_extraction: np.ndarray | None = None
    l_extraction: np.ndarray | None = None
    R_extraction: np.ndarray | None = None
    v_extraction: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def select(self, keep: np.ndarray) -> PlaneRows:
        """The rows ``keep`` (boolean mask or indices); plane and feature indices unchanged."""
        values: dict[str, Any] = {}  # the fields' arrays (or None)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            values[f.name] = None if v is None else v[keep]
        return dataclasses.replace(self, **values)

    def scaled(self, f_offset: float, f_tilt: float) -> PlaneRows:
        """The rows with their offset sigma times ``f_offset`` and their normal covariance times
        ``f_tilt``^2 (variance factors of the two components, see ``lidar.adjustment.variance_components``)."""
        if f_offset == 1.0 and f_tilt == 1.0:
            return self
        return dataclasses.replace(self, sigma_d=self.sigma_d * f_offset, cov_n_scanner=self.cov_n_scanner * f_tilt**2)

    @property
    def mount_terms(self) -> tuple[np.ndarray, ...] | None:
        """(sensitivity, M_, l_, R_, v_extraction) for :func:`plane_residuals`, or None (rigid model)."""
        if self.sensitivity is None or not np.any(self.sensitivity):
            return None
        M, lever, R, v = self.M_extraction, self.l_extraction, self.R_extraction, self.v_extraction
        if M is None or lever is None or R is None or v is None:
            raise EstimationError("plane rows with a mount sensitivity need the extraction mount, rotation and velocity")
        return self.sensitivity, M, lever, R, v

    @classmethod
    def from_association(cls, features: PlaneFeatures, assoc: PlaneAssociation) -> PlaneRows:
        """Gather the rows of ``assoc`` (its ``feature``/``plane`` indices)."""
        f, pl = assoc.feature, assoc.plane
        sub = features.select(f)
        P = assoc.planes
        return cls(
            t_ns=sub.t_ns,
            c_scanner=sub.c_scanner,
            n_scanner=sub.n_scanner,
            sigma_d=sub.sigma_d,
            cov_n_scanner=sub.normal_covariance_scanner(),
            feature=f,
            plane=pl,
            c0=P.c0[pl],
            n0=P.n0[pl],
            k1_0=P.k1[pl],
            k2_0=P.k2[pl],
            sensitivity=sub.mount_sensitivity,
            M_extraction=sub.M_extraction,
            l_extraction=sub.l_extraction,
            R_extraction=sub.R_extraction,
            v_extraction=sub.v_extraction,
        )


@dataclass(frozen=True, eq=False)
class PlaneResiduals:
    """Residuals (m, 3) = (r_d, r_1, r_2) and Jacobian blocks (m, 3, 3) (see the module docstring).

    Whitened when a whitening matrix was given (then J = W J_raw).
    """

    r: np.ndarray
    J_rot: np.ndarray | None = None
    J_pos: np.ndarray | None = None
    J_vel: np.ndarray | None = None
    J_lever: np.ndarray | None = None
    J_boresight: np.ndarray | None = None
    J_plane: np.ndarray | None = None


def object_plane(
    plane_params: np.ndarray, c0: np.ndarray, n0: np.ndarray, k1_0: np.ndarray, k2_0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Current object planes: c = c0 + d n0, (n, k1, k2) = Exp(alpha k1_0 + beta k2_0) (n0, k1_0, k2_0).

    plane_params: (m, 3) (d, alpha, beta); the rest (m, 3).  Returns c, n, k1, k2 (m, 3).
    """
    prm = np.asarray(plane_params, dtype=float)
    Q = so3.exp(prm[:, 1:2] * k1_0 + prm[:, 2:3] * k2_0)
    return (
        c0 + prm[:, 0:1] * n0,
        np.einsum("nij,nj->ni", Q, n0),
        np.einsum("nij,nj->ni", Q, k1_0),
        np.einsum("nij,nj->ni", Q, k2_0),
    )


def _bcast_mount(M: np.ndarray, lever: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    M = np.asarray(M, dtype=float)
    lever = np.asarray(lever, dtype=float)
    if M.shape == (3, 3):
        M = np.broadcast_to(M, (m, 3, 3))
    if lever.shape == (3,):
        lever = np.broadcast_to(lever, (m, 3))
    if M.shape != (m, 3, 3) or lever.shape != (m, 3):
        raise EstimationError(f"plane residuals: mount shapes {M.shape}, {lever.shape} do not fit {m} rows")
    return M, lever


def plane_residuals(
    R_map_imu: np.ndarray,
    p_map_imu: np.ndarray,
    c_scanner: np.ndarray,
    n_scanner: np.ndarray,
    M_imu_scanner: np.ndarray,
    l_imu_scanner: np.ndarray,
    plane_params: np.ndarray,
    c0: np.ndarray,
    n0: np.ndarray,
    k1_0: np.ndarray,
    k2_0: np.ndarray,
    *,
    whitening: np.ndarray | None = None,
    jacobians: bool = True,
    mount_terms: tuple[np.ndarray, ...] | None = None,
    v_map_imu: np.ndarray | None = None,
) -> PlaneResiduals:
    """Residuals of eq. 2.5 and their Jacobian blocks, vectorized over m correspondences.

    Args:
        R_map_imu: (m, 3, 3) rotation imu -> map at each feature's time; p_map_imu: (m, 3) m.
        c_scanner, n_scanner: (m, 3) feature centre (m) and unit normal, scanner frame.
        M_imu_scanner: (3, 3) or (m, 3, 3) boresight; l_imu_scanner: (3,) or (m, 3) lever, imu axes.
        plane_params: (m, 3) (d [m], alpha [rad], beta [rad]) of each row's object plane.
        c0, n0, k1_0, k2_0: (m, 3) the object planes' initial centre, normal and in-plane axes.
        whitening: optional (m, 3, 3) matrices W (see :func:`plane_whitening`): returns W r, W J.
        jacobians: compute the Jacobian blocks.
        mount_terms: optional (K (m, 6, 9), M_0 (m, 3, 3), l_0 (m, 3), R_0 (m, 3, 3), v_0 (m, 3)): the
            features' sensitivity, extraction mount and extraction trajectory rotation and
            velocity (module docstring); None = rigid model.
        v_map_imu: (m, 3) the trajectory's velocity at the feature times, m/s (with mount_terms).
    """
    R = np.asarray(R_map_imu, dtype=float)
    m = R.shape[0]
    M, lever = _bcast_mount(M_imu_scanner, l_imu_scanner, m)
    p = np.asarray(p_map_imu, dtype=float)
    cs = np.asarray(c_scanner, dtype=float)
    ns = np.asarray(n_scanner, dtype=float)
    prm = np.asarray(plane_params, dtype=float)
    w = prm[:, 1:2] * k1_0 + prm[:, 2:3] * k2_0
    Q = so3.exp(w)
    n = np.einsum("nij,nj->ni", Q, n0)
    k1 = np.einsum("nij,nj->ni", Q, k1_0)
    k2 = np.einsum("nij,nj->ni", Q, k2_0)
    c = c0 + prm[:, 0:1] * n0
    y = np.einsum("nij,nj->ni", M, cs) + lever  # imu frame
    nu = np.einsum("nij,nj->ni", M, ns)
    if mount_terms is not None:
        Ks, M0, l0, R0, v0 = (np.asarray(a, dtype=float) for a in mount_terms)
        if v_map_imu is None:
            raise EstimationError("plane residuals: the sensitivity terms need the trajectory's velocity")
        v = np.asarray(v_map_imu, dtype=float)
        phi = so3.log(R @ np.swapaxes(R0, 1, 2))  # the trajectory's rotation away from the extraction one, map axes
        db = so3.log(np.swapaxes(M0, 1, 2) @ M)
        dm = np.concatenate([lever - l0, db, v - v0 + np.cross(v, phi)], axis=1)
        y = y + np.einsum("nij,nj->ni", Ks[:, :3], dm)
        nu = nu + np.einsum("nij,nj->ni", Ks[:, 3:], dm)
    c_t = np.einsum("nij,nj->ni", R, y) + p
    n_t = np.einsum("nij,nj->ni", R, nu)
    dc = c - c_t
    r = np.stack(
        [np.einsum("ij,ij->i", dc, n), np.einsum("ij,ij->i", n_t, k1), np.einsum("ij,ij->i", n_t, k2)], axis=1
    )
    Wm = None if whitening is None else np.asarray(whitening, dtype=float)
    if Wm is not None and Wm.shape != (m, 3, 3):
        raise EstimationError(f"plane residuals: whitening has shape {Wm.shape}, expected ({m}, 3, 3)")
    if not jacobians:
        return PlaneResiduals(r if Wm is None else np.einsum("nij,nj->ni", Wm, r))

    nR = np.einsum("ni,nij->nj", n, R)  # n^T R (m, 3)
    k1R = np.einsum("ni,nij->nj", k1, R)
    k2R = np.einsum("ni,nij->nj", k2, R)
    hy, hnu = so3.hat(y), so3.hat(nu)
    J_rot = np.stack(
        [
            np.einsum("nj,njk->nk", nR, hy),
            -np.einsum("nj,njk->nk", k1R, hnu),
            -np.einsum("nj,njk->nk", k2R, hnu),
        ],
        axis=1,
    )
    J_pos = np.zeros((m, 3, 3))
    J_pos[:, 0, :] = -n
    J_lever = np.zeros((m, 3, 3))
    J_lever[:, 0, :] = -nR
    nRM = np.einsum("nj,njk->nk", nR, M)
    k1RM = np.einsum("nj,njk->nk", k1R, M)
    k2RM = np.einsum("nj,njk->nk", k2R, M)
    hcs, hns = so3.hat(cs), so3.hat(ns)
    J_b = np.stack(
        [
            np.einsum("nj,njk->nk", nRM, hcs),
            -np.einsum("nj,njk->nk", k1RM, hns),
            -np.einsum("nj,njk->nk", k2RM, hns),
        ],
        axis=1,
    )
    J_vel = np.zeros((m, 3, 3))  # the rigid model has no velocity response
    if mount_terms is not None:
        # y += K_c dm, nu += K_n dm; dm = (l - l_0, Log(M_0^T M), v - v_0 + v x phi) moves with
        #   the lever:      d(dl)/dl = I
        #   the boresight:  M Exp(eps) -> d(db)/d(eps) = Jr^-1(db)
        #   the trajectory: R Exp(delta) = Exp(R delta) R -> d(phi) = Jl^-1(phi) R delta, d(v x phi) = [v]x d(phi)
        #   the velocity:   d(v - v_0 + v x phi)/dv = I - [phi]x
        rows_R = (nR, k1R, k2R)
        _add_sensitivity_response(J_lever, Ks[:, :, :3], rows_R)
        _add_sensitivity_response(J_b, Ks[:, :, 3:6] @ so3.right_jacobian_inv(db), rows_R)
        _add_sensitivity_response(J_rot, Ks[:, :, 6:] @ (so3.hat(v) @ so3.right_jacobian_inv(-phi) @ R), rows_R)
        _add_sensitivity_response(J_vel, Ks[:, :, 6:] @ (np.eye(3)[None] - so3.hat(phi)), rows_R)
    # d(Q v)/dw = -Q hat(v) Jr(w); w = alpha k1_0 + beta k2_0
    Jr = so3.right_jacobian(w)
    A = np.stack([k1_0, k2_0], axis=2)  # (m, 3, 2) dw/d(alpha, beta)
    JrA = Jr @ A
    dn = -Q @ so3.hat(n0) @ JrA  # (m, 3, 2)
    dk1 = -Q @ so3.hat(k1_0) @ JrA
    dk2 = -Q @ so3.hat(k2_0) @ JrA
    J_plane = np.zeros((m, 3, 3))
    J_plane[:, 0, 0] = np.einsum("ij,ij->i", n0, n)
    J_plane[:, 0, 1:] = np.einsum("ni,nij->nj", dc, dn)
    J_plane[:, 1, 1:] = np.einsum("ni,nij->nj", n_t, dk1)
    J_plane[:, 2, 1:] = np.einsum("ni,nij->nj", n_t, dk2)
    if Wm is not None:
        r = np.einsum("nij,nj->ni", Wm, r)
        J_rot, J_pos, J_vel, J_lever, J_b, J_plane = (Wm @ J for J in (J_rot, J_pos, J_vel, J_lever, J_b, J_plane))
    return PlaneResiduals(r, J_rot, J_pos, J_vel, J_lever, J_b, J_plane)


def _add_sensitivity_response(J: np.ndarray, G: np.ndarray, rows_R: tuple[np.ndarray, ...]) -> None:
    """J (m, 3, 3) += the rows' response to a change moving (y, nu) by G = [G_c; G_n] (m, 6, 3).

    rows_R: (n^T R, k1^T R, k2^T R); r_d = (c - R y - p) . n and r_i = (R nu) . k_i.
    """
    nR, k1R, k2R = rows_R
    J[:, 0, :] -= np.einsum("nj,njk->nk", nR, G[:, :3])
    J[:, 1, :] += np.einsum("nj,njk->nk", k1R, G[:, 3:])
    J[:, 2, :] += np.einsum("nj,njk->nk", k2R, G[:, 3:])


def plane_whitening(
    R_map_imu: np.ndarray,
    M_imu_scanner: np.ndarray,
    sigma_d: np.ndarray,
    cov_n_scanner: np.ndarray,
    k1: np.ndarray,
    k2: np.ndarray,
) -> np.ndarray:
    """(m, 3, 3) whitening W with W Cov(r) W^T = I (block diagonal: r_d, then (r_1, r_2)).

    Args:
        R_map_imu: (m, 3, 3); M_imu_scanner: (3, 3) or (m, 3, 3).
        sigma_d: (m,) sigma of r_d, m (``PlaneFeatures.sigma_d``).
        cov_n_scanner: (m, 3, 3) feature normal covariance in the scanner frame.
        k1, k2: (m, 3) current in-plane axes of the rows' object planes (:func:`object_plane`).
    """
    R = np.asarray(R_map_imu, dtype=float)
    m = R.shape[0]
    M, _ = _bcast_mount(M_imu_scanner, np.zeros(3), m)
    RM = R @ M
    K = np.stack([k1, k2], axis=2)  # (m, 3, 2)
    B = np.swapaxes(K, 1, 2) @ RM  # (m, 2, 3)
    S = B @ cov_n_scanner @ np.swapaxes(B, 1, 2)  # (m, 2, 2)
    a = np.maximum(S[:, 0, 0], _TILT_VAR_FLOOR)
    b = S[:, 0, 1]
    c = np.maximum(S[:, 1, 1] - b * b / a, _TILT_VAR_FLOOR)  # Schur complement
    # S = L L^T with L = [[sqrt a, 0], [b/sqrt a, sqrt c]];  W = L^-1
    sa, sc = np.sqrt(a), np.sqrt(c)
    W = np.zeros((m, 3, 3))
    W[:, 0, 0] = 1.0 / np.maximum(np.asarray(sigma_d, dtype=float), _SIGMA_D_FLOOR)
    W[:, 1, 1] = 1.0 / sa
    W[:, 2, 1] = -b / (sa * sa * sc)
    W[:, 2, 2] = 1.0 / sc
    return W


def evaluate_plane_rows(
    rows: PlaneRows,
    R_map_imu: np.ndarray,
    p_map_imu: np.ndarray,
    M_imu_scanner: np.ndarray,
    l_imu_scanner: np.ndarray,
    plane_params: np.ndarray,
    *,
    whiten: bool = True,
    jacobians: bool = True,
    v_map_imu: np.ndarray | None = None,
) -> PlaneResiduals:
    """The plane constraints of ``rows`` at a state, whitened with the weights of that state.

    Args:
        rows: the correspondences (:meth:`PlaneRows.from_association`).
        R_map_imu, p_map_imu, v_map_imu: (K, 3, 3), (K, 3), (K, 3) trajectory at ``rows.t_ns``
            (the velocity is needed when the rows carry sensitivity terms).
        M_imu_scanner, l_imu_scanner: boresight (3, 3) and lever arm (3,).
        plane_params: (P, 3) (d, alpha, beta) of all object planes (rows index them by ``rows.plane``).
    """
    prm = np.asarray(plane_params, dtype=float)[rows.plane]
    W = None
    if whiten:
        _, _, k1, k2 = object_plane(prm, rows.c0, rows.n0, rows.k1_0, rows.k2_0)
        W = plane_whitening(R_map_imu, M_imu_scanner, rows.sigma_d, rows.cov_n_scanner, k1, k2)
    return plane_residuals(
        R_map_imu, p_map_imu, rows.c_scanner, rows.n_scanner, M_imu_scanner, l_imu_scanner, prm,
        rows.c0, rows.n0, rows.k1_0, rows.k2_0, whitening=W, jacobians=jacobians, mount_terms=rows.mount_terms,
        v_map_imu=v_map_imu,
    )


def robust_sqrt_weights(r_whitened: np.ndarray, loss: str, threshold: float) -> np.ndarray:
    """(m,) square-root IRLS weights of correspondences from their whitened residual norms.

    loss: "cauchy" (rho = c^2 log(1 + s/c^2), weight 1/(1 + s/c^2)), "huber" (weight
    min(1, c/|r|)) or "none"; s = |r|^2, c = threshold (``lidar.adjustment.robust_threshold``).
    Multiply the rows' residuals and Jacobians by these.
    """
    r = np.asarray(r_whitened, dtype=float)
    s = np.sum(r * r, axis=1)
    if loss == "none":
        return np.ones(r.shape[0])
    c2 = float(threshold) ** 2
    if loss == "cauchy":
        out: np.ndarray = 1.0 / np.sqrt(1.0 + s / c2)
        return out
    if loss == "huber":
        a = np.sqrt(s)
        return np.sqrt(np.where(a <= threshold, 1.0, threshold / np.maximum(a, 1e-300)))
    raise ConfigError(f"lidar.adjustment.robust_loss: unknown loss {loss!r} (huber, cauchy, none)")
