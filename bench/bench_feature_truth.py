"""How honest the plane features' covariances are: their true errors against the simulator's mesh.

    .venv/bin/python bench/bench_feature_truth.py --dataset DIR --out OUT

DIR: written by ``kls-fusion simulate`` (truth/trajectory.tum, calibration.yaml, scene.ply,
scene_labels.npz); OUT: ``kls-fusion process``'s output folder (its features/result.pkl).  Each
feature's centre and normal go through the true trajectory and mount (with the feature's mount
sensitivity at the true mount, as the plane constraints use it) and are compared with the true
triangle under the centre.  Prints, for the features on planar triangles within 6 sigma: the
offset and the two tilt errors divided by their claimed sigma (RMS, 1 = honest) overall, per
surface class and per elongation l2 / l1, the tilt error per sigma bin (a floor shows as errors
that stop shrinking), and how correlated the errors of one segment are (the variance of a
segment's mean z times its count over the single-feature variance: 1 = independent).
"""
from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rms(x: np.ndarray, axis: int | None = 0) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=axis))


def main() -> int:
    import yaml

    from kls_fusion.evaluation.mesh_distance import MeshDistance
    from kls_fusion.evaluation.trajectory_errors import interpolate_poses
    from kls_fusion.geometry import so3
    from kls_fusion.io.clouds import read_mesh
    from kls_fusion.io.tum import read_tum

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rigid", action="store_true", help="leave the mount sensitivity out (the rigid feature model)")
    args = ap.parse_args()
    truth_dir = Path(args.dataset) / "truth"
    with open(Path(args.out) / "features" / "result.pkl", "rb") as fh:
        saved = pickle.load(fh)
    F = saved["features"] if isinstance(saved, dict) else saved
    ext = yaml.safe_load((truth_dir / "calibration.yaml").read_text())["extrinsics"]
    M, ls = np.asarray(ext["M_scanner"], float).reshape(3, 3), np.asarray(ext["l_scanner"], float)
    truth = read_tum(truth_dir / "trajectory.tum")
    p, q, ok = interpolate_poses(truth, F.t_ns)
    R = so3.quat_to_matrix(q)
    y, nu = F.c_scanner @ M.T + ls, F.n_scanner @ M.T
    if F.mount_sensitivity is not None and not args.rigid:
        db = so3.log(np.swapaxes(F.M_extraction, 1, 2) @ M)
        ts = (truth.t_ns - truth.t_ns[0]) * 1e-9
        v_true = np.gradient(truth.p, ts, axis=0)
        tf = (F.t_ns - truth.t_ns[0]) * 1e-9
        dv = np.column_stack([np.interp(tf, ts, v_true[:, k]) for k in range(3)]) - F.v_extraction
        dm = np.concatenate([ls - F.l_extraction, db, dv], axis=1)  # (the trajectory-rotation shear is left out)
        y = y + np.einsum("nij,nj->ni", F.mount_sensitivity[:, :3], dm)
        nu = nu + np.einsum("nij,nj->ni", F.mount_sensitivity[:, 3:], dm)
        nu /= np.linalg.norm(nu, axis=1, keepdims=True)

    def to_map(v: np.ndarray) -> np.ndarray:
        return np.einsum("nij,nj->ni", R, v)

    c, n = to_map(y) + p, to_map(nu)
    e1, e2 = to_map(F.e1_scanner @ M.T), to_map(F.e2_scanner @ M.T)
    mesh = read_mesh(truth_dir / "scene.ply")
    hit = MeshDistance(mesh.vertices, mesh.triangles, planar=mesh.planar, max_distance=0.1).query(c)
    tri = hit.triangle
    on = ok & (tri >= 0) & np.isfinite(hit.distance) & (np.abs(hit.distance) < 0.05)
    on &= np.asarray(mesh.planar, bool)[np.maximum(tri, 0)]
    V, T = mesh.vertices, mesh.triangles[tri[on]]
    nt = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    nt /= np.linalg.norm(nt, axis=1, keepdims=True)
    nt *= np.sign(np.einsum("ij,ij->i", nt, n[on]))[:, None]
    err = np.column_stack([np.einsum("ij,ij->i", c[on] - V[T[:, 0]], nt),
                           np.einsum("ij,ij->i", n[on] - nt, e1[on]), np.einsum("ij,ij->i", n[on] - nt, e2[on])])
    ev, N = F.eigenvalues[on], F.n_points[on]
    sig = np.column_stack([F.sigma_d[on], np.sqrt(ev[:, 2] / (N * ev[:, 0])), np.sqrt(ev[:, 2] / (N * ev[:, 1]))])
    z = err / sig
    keep = np.all(np.abs(z) < 6.0, axis=1)
    print(f"{len(F.t_ns)} features, {on.sum()} on planar triangles, {keep.sum()} within 6 sigma"
          f" ({'rigid model' if args.rigid else 'with the mount sensitivity'})")
    print("RMS(error / sigma) offset / tilt e1 / tilt e2: " + " / ".join(f"{x:.2f}" for x in _rms(z[keep])))
    print(f"  offsets: RMS error {1e3 * _rms(err[keep, 0], None):.2f} mm, RMS sigma {1e3 * _rms(sig[keep, 0], None):.2f} mm")
    labels_path = truth_dir / "scene_labels.npz"
    if labels_path.exists():
        labels = np.load(labels_path)
        cls = labels["class_id"][tri[on]]
        for k in np.unique(cls[keep]):
            m = keep & (cls == k)
            print(f"  {str(labels['class_names'][k]):<10} {m.sum():7d}: " + " / ".join(f"{x:.2f}" for x in _rms(z[m])))
    ratio = ev[:, 1] / ev[:, 0]
    for lo, hi in ((0.0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, 1.01)):
        m = keep & (ratio >= lo) & (ratio < hi)
        if m.any():
            print(f"  l2/l1 {lo:.1f}-{min(hi, 1.0):.1f} {m.sum():7d}: tilts " + " / ".join(f"{x:.2f}" for x in _rms(z[m, 1:])))
    tilt_err, tilt_sig = np.concatenate([err[keep, 1], err[keep, 2]]), np.concatenate([sig[keep, 1], sig[keep, 2]])
    for lo, hi in ((0.0, 2e-4), (2e-4, 4e-4), (4e-4, 8e-4)):
        m = (tilt_sig >= lo) & (tilt_sig < hi)
        if m.sum() > 10:
            e, s = _rms(tilt_err[m], None), _rms(tilt_sig[m], None)
            print(f"  tilt sigma {1e3 * lo:.1f}-{1e3 * hi:.1f} mrad ({m.sum()}): RMS error {1e3 * e:.3f} mrad against "
                  f"{1e3 * s:.3f}; floor sqrt(e^2 - s^2) {1e3 * np.sqrt(max(e * e - s * s, 0.0)):.3f} mrad")
    seg = F.segment[on][keep]
    _, inv, cnt = np.unique(seg, return_inverse=True, return_counts=True)
    big = cnt >= 20
    for k, name in enumerate(("offset", "tilt e1", "tilt e2")):
        zk = z[keep, k]
        mean = np.bincount(inv, zk) / cnt
        print(f"  within-segment correlation, {name}: {np.mean(mean[big] ** 2 * cnt[big]) / np.mean(zk ** 2):.2f}"
              f" ({big.sum()} segments of >= 20 features)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
