"""Mount sensitivity of swept plane features: the first-order model against refitting the points."""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.plane_residuals import plane_residuals
from kls_fusion.geometry import so3
from kls_fusion.lidar.georeference import PoseInterpolator, ScannerMount, vectors_to_scanner
from kls_fusion.lidar.mount_sensitivity import mount_sensitivity
from msg_adapters.containers import PoseSamples


def _pca(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    c = x.mean(axis=0)
    w, V = np.linalg.eigh(np.cov((x - c).T, bias=True))
    return c, V[:, 0], V[:, ::-1][:, :2].T, w[::-1]


def _swept_patches(rng: np.random.Generator):  # type: ignore[no-untyped-def]
    """A head turning at 150 deg/s on a moving carrier; ground, wall and slanted patches, each
    scanned over 0.1 s (0.26 rad of head rotation)."""
    t_ns = np.arange(0, 400_000_001, 1_000_000, dtype=np.int64)  # 1 kHz poses over 0.4 s
    ts = t_ns * 1e-9
    yaw = 2.618 * ts
    R = so3.exp(np.stack([0.02 * np.sin(3 * ts), 0.01 * np.cos(2 * ts), yaw], axis=1))
    p = np.stack([5.0 * ts, 0.3 * ts, 0.01 * np.sin(ts)], axis=1)
    traj = PoseInterpolator(PoseSamples(t_ns, p, so3.matrix_to_quat(R)))
    mount = ScannerMount(so3.euler_zyx_to_matrix(np.radians(90.3), np.radians(-0.2), np.radians(0.4)),
                         np.array([0.05, -0.02, 0.25]))
    patches = [  # centre, normal
        (np.array([3.0, 1.0, -1.8]), np.array([0.0, 0.0, 1.0])),
        (np.array([1.0, 6.0, 0.5]), np.array([0.1, -1.0, 0.0])),
        (np.array([-4.0, -2.0, 1.0]), np.array([0.6, 0.3, 0.7])),
    ]
    xs, ts_pts, labels = [], [], []
    for j, (c, n) in enumerate(patches):
        n = n / np.linalg.norm(n)
        a = np.cross(n, [0.3, 0.2, 0.9])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        k = 400
        # the scan line sweeps across the patch along a: acquisition time follows that coordinate
        uv = rng.uniform(-0.5, 0.5, size=(k, 2))
        uv = uv[np.argsort(uv[:, 0])]
        xs.append(c + uv[:, :1] * a + uv[:, 1:] * b + 1e-4 * rng.normal(size=(k, 1)) * n)
        ts_pts.append((100_000_000 * j + (uv[:, 0] + 0.5) * 99_000_000).astype(np.int64))
        labels.append(np.full(k, j))
    x_map, t_pts, labels = np.concatenate(xs), np.concatenate(ts_pts), np.concatenate(labels)
    Ri, pi = traj.pose_at(t_pts)
    x_imu = np.einsum("nji,nj->ni", Ri, x_map - pi)
    x_scanner = mount.imu_to_scanner(x_imu)
    return traj, mount, x_map, x_scanner, t_pts, labels


def _features(traj, mount, x_scanner, t_pts, labels):  # type: ignore[no-untyped-def]
    """Feature (t, c_s, n_s, e1, e2, eigenvalues) of every patch georeferenced with ``mount``."""
    Ri, pi = traj.pose_at(t_pts)
    x = np.einsum("nij,nj->ni", Ri, mount.scanner_to_imu(x_scanner)) + pi
    out = []
    for j in range(labels.max() + 1):
        sel = labels == j
        c, n, E, w = _pca(x[sel])
        t = np.array([int(np.mean(t_pts[sel]))], dtype=np.int64)
        c_s, n_s = vectors_to_scanner(t, c[None], n[None], traj, mount)
        if n_s[0] @ c_s[0] > 0:
            n_s, n = -n_s, -n
        out.append((t, c_s[0], n_s[0], E, w, c, n))
    return x, out


def test_sensitivity_predicts_the_refitted_plane_of_swept_points() -> None:
    rng = np.random.default_rng(0)
    traj, mount, _, x_scanner, t_pts, labels = _swept_patches(rng)
    x0, feats = _features(traj, mount, x_scanner, t_pts, labels)
    m = len(feats)
    t_f = np.concatenate([f[0] for f in feats])
    c_s = np.stack([f[1] for f in feats])
    n_s = np.stack([f[2] for f in feats])
    K = mount_sensitivity(labels, t_pts, x_scanner, x0, t_f, c_s, n_s, traj, mount, max_points=10**6)
    assert K.shape == (m, 6, 6)
    # from 64 of the 400 points per feature: the same sensitivity to a few percent
    K64 = mount_sensitivity(labels, t_pts, x_scanner, x0, t_f, c_s, n_s, traj, mount)
    assert np.abs(K64 - K).max() < 0.1 * np.abs(K).max()
    R_t, p_t = traj.pose_at(t_f)
    terms = (K, np.broadcast_to(mount.M_imu_scanner, (m, 3, 3)), np.broadcast_to(mount.l_imu_scanner, (m, 3)))
    err_rigid, err_model = [], []
    for trial in range(6):
        d_l = rng.normal(size=3) * 0.002
        d_b = rng.normal(size=3) * np.radians(0.03)
        moved = mount.perturbed(d_l, d_b)
        _, refit = _features(traj, moved, x_scanner, t_pts, labels)
        c_ref = np.stack([f[5] for f in refit])
        n_ref = np.stack([f[6] for f in refit])
        # the plane constraints against the refitted planes as object planes: zero for a perfect model
        zeros = np.zeros((m, 3))
        k1 = np.cross(n_ref, [0.3, 0.2, 0.9])
        k1 /= np.linalg.norm(k1, axis=1, keepdims=True)
        k2 = np.cross(n_ref, k1)
        args = (R_t, p_t, c_s, n_s, moved.M_imu_scanner, moved.l_imu_scanner, zeros, c_ref, n_ref, k1, k2)
        err_rigid.append(np.abs(plane_residuals(*args, jacobians=False).r).max(axis=0))
        err_model.append(np.abs(plane_residuals(*args, jacobians=False, mount_terms=terms).r).max(axis=0))
    err_rigid, err_model = np.array(err_rigid), np.array(err_model)
    # the rigid model errs by ~1e-4 rad in tilt (~0.2 of the boresight change) and ~0.01 mm in offset;
    # the swept model leaves the second-order rest and the noise terms it neglects
    assert err_rigid[:, 1:].max() > 5e-5 and err_rigid[:, 0].max() > 1e-5
    assert err_model[:, 1:].max() < 0.05 * err_rigid[:, 1:].max()
    assert err_model[:, 0].max() < 0.01 * err_rigid[:, 0].max()


def test_features_pickled_before_the_mount_fields_unpickle_with_the_rigid_defaults() -> None:
    import pickle

    from kls_fusion.lidar.features import PlaneFeatures

    f = PlaneFeatures.empty()
    old = {k: v for k, v in f.__dict__.items() if k not in ("mount_sensitivity", "M_extraction", "l_extraction")}
    g = PlaneFeatures.__new__(PlaneFeatures)
    g.__setstate__(old)
    assert g.mount_sensitivity.shape == (0, 6, 6) and g.M_extraction.shape == (0, 3, 3)
    assert pickle.loads(pickle.dumps(f)).l_extraction.shape == (0, 3)
