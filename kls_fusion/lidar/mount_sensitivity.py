"""How a plane feature's fitted plane moves with the scanner mount (lever arm and boresight).

A feature is fitted to points acquired while the head turns (a ground patch near the scanner
spans 0.1-0.3 rad of azimuth), each georeferenced through its own pose (eq. 2.6):

    x_i = R_i (M c_i + l) + p_i,      R_i = R_map_imu(t_i), c_i the scanner-frame point.

The plane constraints model the feature as rigid in the scanner frame at one time t
(``c~ = R_t (M c_s + l) + p_t``, ``n~ = R_t M n_s``), which moves with the mount differently
from the swept fit: for a swept patch the map-frame normal hardly depends on some boresight
directions that the rigid model makes it depend on, so the features would hold the boresight
at the value they were extracted with.  The first-order sensitivity of the fit fixes that.

For a mount perturbation ``dm = (dl, db)`` (lever arm, right perturbation ``M Exp(db)``) the
points move by ``dx_i = A_i dm`` with ``A_i = [R_i, -R_i M [c_i]x]`` (3 x 6).  To first order
the PCA centroid moves by ``mean(A_i) dm`` and the normal by

    dn = -P G dm,   G = mean((x_i - c) n^T A_i),   P = e1 e1^T / (l1 - l3) + e2 e2^T / (l2 - l3)

(eigenvector perturbation; the terms with ``(x_i - c) . n`` vanish on a plane).  The rigid
model predicts ``[R_t, -R_t M [c_s]x]`` for the centroid and ``[0, -R_t M [n_s]x]`` for the
normal.  :func:`mount_sensitivity` returns the difference, rotated into the imu frame at t:

    K = R_t^T [[mean(A_i) - A_c,rigid], [-P G - A_n,rigid]]     (6 x 9: rows centre, normal)

and the plane constraints use ``y = M c_s + l + K_c dm`` and ``nu = M n_s + K_n dm`` with
``dm`` the departure from the extraction state
(:func:`kls_fusion.estimation.residuals.plane_residuals.plane_residuals`).  At the extraction state
the model is unchanged; its derivative is the swept fit's.

The trajectory's own first-order motion over the sweep enters through a velocity change
``dv`` (map frame): it moves point i by ``(t_i - t) dv`` -- a shear of the patch along its
acquisition time that tilts it (a facade swept at range r by a head turning at omega, seen
from a carrier at speed v, tilts by ``dv / (r omega)``), which the rigid model, evaluating
the trajectory at t only, cannot produce.  K therefore has nine columns, ``dm = (dl, db, dv)``,
the last three with ``A_i = (t_i - t) I`` and no rigid part.  A rotation of the trajectory,
map-fixed over the sweep, turns each point about its own imu position: the rigid turn about
the feature's plus the shear of ``dv = v x phi``; the plane constraints add it there
(:mod:`kls_fusion.estimation.residuals.plane_residuals`).

K is a geometric property of the patch (its extent and the sweep of the head across it), so
it is computed on at most ``max_points`` points per feature, evenly spaced in acquisition
order, with the centroid, axes and eigenvalues of that subset (a consistent PCA
perturbation; the rigid reference is taken at the subset's centroid): the cost stays a
fraction of the plane detection's.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.georeference import ScannerMount


def _group_mean(labels: np.ndarray, values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(m, *shape) means of values (n, *shape) over labels (n,) in [0, m)."""
    m = counts.shape[0]
    flat = values.reshape(values.shape[0], -1)
    out = np.empty((m, flat.shape[1]))
    for k in range(flat.shape[1]):  # a few dozen components, each vectorized over the points
        out[:, k] = np.bincount(labels, weights=flat[:, k], minlength=m)
    out /= np.maximum(counts, 1)[:, None]
    return out.reshape((m, *values.shape[1:]))


def _even_subset(labels: np.ndarray, m: int, max_points: int) -> np.ndarray:
    """Indices of at most ~max_points points per label (>= 0), evenly spaced in index order."""
    sel = np.flatnonzero(labels >= 0)
    if sel.size == 0:
        return sel
    lab = labels[sel]
    order = np.argsort(lab, kind="stable")  # by label, acquisition order within
    counts = np.bincount(lab, minlength=m)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(sel.size) - starts[lab[order]]
    stride = np.maximum(1, -(-counts // max_points))  # ceil
    keep = order[rank % stride[lab[order]] == 0]
    return np.sort(sel[keep])


def mount_sensitivity(
    labels: np.ndarray,
    t_ns: np.ndarray,
    x_scanner: np.ndarray,
    x_map: np.ndarray,
    t_feature_ns: np.ndarray,
    c_scanner: np.ndarray,
    n_scanner: np.ndarray,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
    *,
    max_points: int = 64,
) -> np.ndarray:
    """(m, 6, 9) sensitivity K of m features (see the module docstring): rows centre, normal (imu
    frame at t); columns lever arm, boresight, velocity (map frame, m/s).

    Args:
        labels: (n,) feature index of every point or -1; t_ns: (n,) int64 point times;
            x_scanner, x_map: (n, 3) the points in the scanner frame and georeferenced.
        t_feature_ns: (m,) feature times; c_scanner, n_scanner: (m, 3) the features (oriented
            normal) in the scanner frame at those times, as the plane constraints use them.
        trajectory, mount: what the points were georeferenced with (the extraction state).
        max_points: points per feature the sensitivity is computed from (evenly spaced).
    """
    m = int(t_feature_ns.shape[0])
    K = np.zeros((m, 6, 9))
    sel = _even_subset(np.asarray(labels), m, max_points)
    if m == 0 or sel.size == 0:
        return K
    lab = labels[sel]
    counts = np.bincount(lab, minlength=m).astype(float)
    M0 = mount.M_imu_scanner
    R_t, p_t = trajectory.pose_at(t_feature_ns)
    B_t = R_t @ M0
    n_map = np.einsum("nij,nj->ni", B_t, n_scanner)  # oriented normal in map
    R_i, _ = trajectory.pose_at(t_ns[sel])
    B_i = R_i @ M0
    c_i = x_scanner[sel]
    hc_i = so3.hat(c_i)
    n_lab = n_map[lab]
    dt = (t_ns[sel] - t_feature_ns[lab]) * 1e-9  # s, the point's time from the feature's
    # u_i = n^T A_i = [R_i^T n, c_i x (B_i^T n), (t_i - t) n]
    u = np.concatenate([np.einsum("nji,nj->ni", R_i, n_lab),
                        np.cross(c_i, np.einsum("nji,nj->ni", B_i, n_lab)), dt[:, None] * n_lab], axis=1)
    centre = _group_mean(lab, x_map[sel], counts)
    d = x_map[sel] - centre[lab]
    G = _group_mean(lab, d[:, :, None] * u[:, None, :], counts)  # (m, 3, 9)
    C = _group_mean(lab, d[:, :, None] * d[:, None, :], counts)  # the subset's PCA
    mean_R = _group_mean(lab, R_i, counts)
    mean_Bc = _group_mean(lab, B_i @ hc_i, counts)
    mean_dt = _group_mean(lab, dt, counts)
    del R_i, B_i, hc_i, u, d
    w, V = np.linalg.eigh(C)  # ascending
    g1 = 1.0 / np.maximum(w[:, 2] - w[:, 0], 1e-12)
    g2 = 1.0 / np.maximum(w[:, 1] - w[:, 0], 1e-12)
    e1, e2 = V[:, :, 2], V[:, :, 1]
    P = g1[:, None, None] * e1[:, :, None] * e1[:, None, :] + g2[:, None, None] * e2[:, :, None] * e2[:, None, :]
    A_c = np.concatenate([mean_R, -mean_Bc, mean_dt[:, None, None] * np.eye(3)], axis=2)
    A_n = -P @ G
    # the rigid model at the subset's own centroid: the swept-minus-rigid difference is a smooth
    # function of the patch, the centroid's own position is not (4 cm off for 64 of 1000 points)
    c_sub = mount.imu_to_scanner(np.einsum("nji,nj->ni", R_t, centre - p_t))
    zero = np.zeros((m, 3, 3))  # the rigid model evaluates the trajectory at t only: no velocity response
    A_c_rigid = np.concatenate([R_t, -B_t @ so3.hat(c_sub), zero], axis=2)
    A_n_rigid = np.concatenate([zero, -B_t @ so3.hat(n_scanner), zero], axis=2)
    Rt_T = np.swapaxes(R_t, 1, 2)
    K[:, :3] = Rt_T @ (A_c - A_c_rigid)
    K[:, 3:] = Rt_T @ (A_n - A_n_rigid)
    K[counts < 5] = 0.0  # too few points for a plane: the rigid model
    return K
