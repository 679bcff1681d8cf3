"""Mount sensitivity of swept plane features: the first-order model against refitting the points."""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.residuals.plane_residuals import plane_residuals
from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.georeference import ScannerMount, vectors_to_scanner
from kls_fusion.lidar.mount_sensitivity import mount_sensitivity
from kls_fusion.types import PoseSamples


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


def _extracted(seed: int, max_points: int = 10**6):  # type: ignore[no-untyped-def]
    """Swept patches, their features and sensitivity K at the extraction state, and the plane
    constraints' sensitivity terms (K, M_0, l_0, R_0, v_0)."""
    rng = np.random.default_rng(seed)
    traj, mount, _, x_scanner, t_pts, labels = _swept_patches(rng)
    x0, feats = _features(traj, mount, x_scanner, t_pts, labels)
    m = len(feats)
    f = {"t": np.concatenate([g[0] for g in feats]), "c_s": np.stack([g[1] for g in feats]),
         "n_s": np.stack([g[2] for g in feats])}
    f["K"] = mount_sensitivity(labels, t_pts, x_scanner, x0, f["t"], f["c_s"], f["n_s"], traj, mount,
                               max_points=max_points)
    R0, _ = traj.pose_at(f["t"])
    f["terms"] = (f["K"], np.broadcast_to(mount.M_imu_scanner, (m, 3, 3)), np.broadcast_to(mount.l_imu_scanner, (m, 3)),
                  R0, traj.velocity_at(f["t"]))
    return rng, traj, mount, x_scanner, t_pts, labels, x0, f


def _refit_errors(traj, mount, x_scanner, t_pts, labels, f):  # type: ignore[no-untyped-def]
    """Max |residual| (r_d, r_1, r_2) of the features against the planes refitted at the state
    (traj, mount) -- zero for a perfect model -- rigid and with the sensitivity terms."""
    _, refit = _features(traj, mount, x_scanner, t_pts, labels)
    c_ref = np.stack([g[5] for g in refit])
    n_ref = np.stack([g[6] for g in refit])
    k1 = np.cross(n_ref, [0.3, 0.2, 0.9])
    k1 /= np.linalg.norm(k1, axis=1, keepdims=True)
    R_t, p_t = traj.pose_at(f["t"])
    args = (R_t, p_t, f["c_s"], f["n_s"], mount.M_imu_scanner, mount.l_imu_scanner, np.zeros((len(n_ref), 3)), c_ref,
            n_ref, k1, np.cross(n_ref, k1))
    rigid = np.abs(plane_residuals(*args, jacobians=False).r).max(axis=0)
    model = np.abs(plane_residuals(*args, jacobians=False, mount_terms=f["terms"],
                                   v_map_imu=traj.velocity_at(f["t"])).r).max(axis=0)
    return rigid, model


def test_sensitivity_predicts_the_refitted_plane_of_swept_points() -> None:
    rng, traj, mount, x_scanner, t_pts, labels, x0, f = _extracted(0)
    assert f["K"].shape == (len(f["t"]), 6, 9)
    # from 64 of the 400 points per feature: the same sensitivity to a few percent
    K64 = mount_sensitivity(labels, t_pts, x_scanner, x0, f["t"], f["c_s"], f["n_s"], traj, mount)
    assert np.abs(K64 - f["K"]).max() < 0.1 * np.abs(f["K"]).max()
    errs = [_refit_errors(traj, mount.perturbed(rng.normal(size=3) * 0.002, rng.normal(size=3) * np.radians(0.03)),
                          x_scanner, t_pts, labels, f) for _ in range(6)]
    err_rigid, err_model = np.array([e[0] for e in errs]), np.array([e[1] for e in errs])
    # the rigid model errs by ~1e-4 rad in tilt (~0.2 of the boresight change) and ~0.01 mm in offset;
    # the swept model leaves the second-order rest and the noise terms it neglects
    assert err_rigid[:, 1:].max() > 5e-5 and err_rigid[:, 0].max() > 1e-5
    assert err_model[:, 1:].max() < 0.05 * err_rigid[:, 1:].max()
    assert err_model[:, 0].max() < 0.01 * err_rigid[:, 0].max()


def _moved(traj: PoseInterpolator, theta: np.ndarray, delay_ns: int, dv: np.ndarray,
           scene: bool = False) -> PoseInterpolator:
    """The trajectory turned by a constant map-frame rotation (about each imu position; with
    ``scene`` about the map origin, positions included: the whole scene turned), read
    ``delay_ns`` later (an IMU delay change) and moving ``dv`` (m/s) faster."""
    t = traj.t_ns[traj.t_ns + delay_ns <= traj.t_ns[-1]]
    R, p = traj.pose_at(t + delay_ns)
    Q = so3.exp(theta)
    p = (p @ Q.T if scene else p) + (t - t[0])[:, None] * 1e-9 * dv
    return PoseInterpolator(PoseSamples(t, p, so3.matrix_to_quat(Q @ R)))


def test_sensitivity_predicts_the_refit_after_a_trajectory_rotation_delay_or_velocity_change() -> None:
    """A heading, tilt or IMU delay change turns every point about its own imu position (a shear
    of the sweep against the rigid turn about the feature's), a velocity change shears it: with the
    extraction trajectory the model predicts the refitted plane, rigid it does not; the whole
    scene turned changes nothing in either."""
    _, traj, mount, x_scanner, t_pts, labels, _, f = _extracted(1)
    zero = np.zeros(3)
    for theta, delay_ns, dv in ((np.radians([0.0, 0.0, 0.05]), 0, zero), (np.radians([0.03, -0.02, 0.0]), 0, zero),
                                (zero, 500_000, zero), (zero, 0, np.array([0.02, -0.01, 0.01]))):
        rigid, model = _refit_errors(_moved(traj, theta, delay_ns, dv), mount, x_scanner, t_pts, labels, f)
        assert rigid[1:].max() > 3e-5
        assert model[1:].max() < 0.01 * rigid[1:].max()
        assert model[0] < 1e-6  # m; the rigid offsets err by < 1e-5 here: a turn hardly moves a centroid
    for theta in (np.radians([0.0, 0.0, 0.2]), np.radians([0.2, -0.1, 0.0])):  # the scene's gauge
        rigid, model = _refit_errors(_moved(traj, theta, 0, zero, scene=True), mount, x_scanner, t_pts, labels, f)
        # exact for the rigid model; second order (|theta|^2 |v| through K) for the model: 2e-6 rad at 0.2 deg
        # (mapping the turn onto a body-fixed mount change erred by 9e-5 about the head axis, 4e-3 about a tilt)
        assert rigid.max() < 1e-12 and model[1:].max() < 5e-6 and model[0] < 1e-7


def test_features_pickled_before_the_mount_fields_unpickle_with_the_rigid_defaults() -> None:
    import pickle

    from kls_fusion.lidar.features import PlaneFeatures

    f = PlaneFeatures.empty()
    old = {k: v for k, v in f.__dict__.items() if k not in ("mount_sensitivity", "M_extraction", "l_extraction")}
    g = PlaneFeatures.__new__(PlaneFeatures)
    g.__setstate__(old)
    assert g.mount_sensitivity.shape == (0, 6, 9) and g.M_extraction.shape == (0, 3, 3)
    assert pickle.loads(pickle.dumps(f)).l_extraction.shape == (0, 3)
