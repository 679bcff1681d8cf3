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

    K = R_t^T [[mean(A_i) - A_c,rigid], [-P G - A_n,rigid]]     (6 x 6: rows centre, normal)

and the plane constraints use ``y = M c_s + l + K_c dm`` and ``nu = M n_s + K_n dm`` with
``dm`` the mount's departure from the extraction mount
(:func:`kls_fusion.estimation.plane_residuals.plane_residuals`).  At the extraction mount
the model is unchanged; its derivative w.r.t. the mount is the swept fit's.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.lidar.georeference import PoseInterpolator, ScannerMount


def _group_mean(labels: np.ndarray, values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(m, *shape) means of values (n, *shape) over labels (n,) in [0, m)."""
    m = counts.shape[0]
    flat = values.reshape(values.shape[0], -1)
    out = np.empty((m, flat.shape[1]))
    for k in range(flat.shape[1]):  # a few dozen components, each vectorized over the points
        out[:, k] = np.bincount(labels, weights=flat[:, k], minlength=m)
    out /= np.maximum(counts, 1)[:, None]
    return out.reshape((m, *values.shape[1:]))


def mount_sensitivity(
    labels: np.ndarray,
    t_ns: np.ndarray,
    x_scanner: np.ndarray,
    x_map: np.ndarray,
    t_feature_ns: np.ndarray,
    c_scanner: np.ndarray,
    n_scanner: np.ndarray,
    e1_map: np.ndarray,
    e2_map: np.ndarray,
    eigenvalues: np.ndarray,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
) -> np.ndarray:
    """(m, 6, 6) sensitivity K of m features (see the module docstring).

    Args:
        labels: (n,) feature index of every point or -1; t_ns: (n,) int64 point times;
            x_scanner, x_map: (n, 3) the points in the scanner frame and georeferenced.
        t_feature_ns: (m,) feature times; c_scanner, n_scanner: (m, 3) the features (oriented
            normal) in the scanner frame at those times, as the plane constraints use them.
        e1_map, e2_map: (m, 3) in-plane principal axes (map); eigenvalues: (m, 3) descending, m^2.
        trajectory, mount: what the points were georeferenced with (the extraction state).
    """
    m = int(t_feature_ns.shape[0])
    K = np.zeros((m, 6, 6))
    sel = np.flatnonzero(labels >= 0)
    if m == 0 or sel.size == 0:
        return K
    lab = labels[sel]
    counts = np.bincount(lab, minlength=m).astype(float)
    M0 = mount.M_imu_scanner
    R_t, _ = trajectory.pose_at(t_feature_ns)
    B_t = R_t @ M0
    n_map = np.einsum("nij,nj->ni", B_t, n_scanner)  # oriented normal in map
    R_i, _ = trajectory.pose_at(t_ns[sel])
    B_i = R_i @ M0
    c_i = x_scanner[sel]
    hc_i = so3.hat(c_i)
    n_lab = n_map[lab]
    # u_i = n^T A_i = [R_i^T n, c_i x (B_i^T n)]
    u = np.concatenate([np.einsum("nji,nj->ni", R_i, n_lab),
                        np.cross(c_i, np.einsum("nji,nj->ni", B_i, n_lab))], axis=1)
    centre = _group_mean(lab, x_map[sel], counts)
    d = x_map[sel] - centre[lab]
    G = _group_mean(lab, d[:, :, None] * u[:, None, :], counts)  # (m, 3, 6)
    mean_R = _group_mean(lab, R_i, counts)
    mean_Bc = _group_mean(lab, B_i @ hc_i, counts)
    del R_i, B_i, hc_i, u, d
    l1, l2, l3 = eigenvalues[:, 0], eigenvalues[:, 1], eigenvalues[:, 2]
    g1 = 1.0 / np.maximum(l1 - l3, 1e-12)
    g2 = 1.0 / np.maximum(l2 - l3, 1e-12)
    P = (g1[:, None, None] * e1_map[:, :, None] * e1_map[:, None, :]
         + g2[:, None, None] * e2_map[:, :, None] * e2_map[:, None, :])
    A_c = np.concatenate([mean_R, -mean_Bc], axis=2)
    A_n = -P @ G
    A_c_rigid = np.concatenate([R_t, -B_t @ so3.hat(c_scanner)], axis=2)
    A_n_rigid = np.concatenate([np.zeros((m, 3, 3)), -B_t @ so3.hat(n_scanner)], axis=2)
    Rt_T = np.swapaxes(R_t, 1, 2)
    K[:, :3] = Rt_T @ (A_c - A_c_rigid)
    K[:, 3:] = Rt_T @ (A_n - A_n_rigid)
    K[counts == 0] = 0.0
    return K
