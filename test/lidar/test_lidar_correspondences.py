"""Correspondences: features of one plane from two passes grouped, distinct planes kept apart."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import Config
from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.correspondences import (
    associate,
    fit_planes,
    georeference_features,
    in_plane_axes,
    reject_outliers,
)
from kls_fusion.sim import lidar_synth as ls
from kls_fusion.types import PoseSamples

SHARED = ("facade", "wall", "road", "sidewalk", "curb")  # seen from both passes


def _check_grouping(assoc, maj, F, names) -> None:  # type: ignore[no-untyped-def]
    planes_of = {}
    for p in range(len(assoc.planes)):
        rows = assoc.feature[assoc.plane == p]
        objs = np.unique(maj[rows])
        assert objs.size == 1, [names[o] for o in objs]  # one object per object plane
        planes_of.setdefault(names[objs[0]], []).append(p)
        assert assoc.planes.n_segments[p] >= 2 and assoc.planes.n_features[p] == rows.size
    for name in SHARED:
        ps = planes_of[name]
        main = max(ps, key=lambda p: assoc.planes.n_features[p])
        segs = np.unique(F.segment[assoc.feature[assoc.plane == main]])
        assert 2 in segs and (0 in segs or 1 in segs), name  # both passes in one plane
    road = planes_of["road"] + planes_of["sidewalk"]
    assert len(set(road)) == len(road)  # road and the 12 cm higher sidewalk never share a plane


def test_two_passes_grouped_with_the_truth_trajectory() -> None:
    tp, grid, F, maj, names = ls.two_passes()
    assoc = associate(F, PoseInterpolator(grid), ls.MOUNT, Config().lidar)
    _check_grouping(assoc, maj, F, names)
    assert len(assoc) > 0.9 * len(F)
    # the object planes are the true ones
    rects = {r.name: r for r in ls.street_scene()}
    for p in range(len(assoc.planes)):
        r = rects[names[maj[assoc.feature[assoc.plane == p][0]]]]
        assert abs(abs(assoc.planes.n0[p] @ r.normal) - 1.0) < 1e-4
        assert abs((assoc.planes.c0[p] - np.asarray(r.c)) @ r.normal) < 0.003
    P = assoc.planes
    np.testing.assert_allclose(np.cross(P.k1, P.k2), P.n0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", P.k1, P.n0), 0.0, atol=1e-12)


def test_two_passes_grouped_with_a_biased_second_pass() -> None:
    """Pass B 4 cm too high, 3.6 cm off horizontally and 0.1 deg in heading (an initial GNSS/IMU trajectory)."""
    tp, grid, F, maj, names = ls.two_passes()
    b = grid.t_ns > ls.T0_NS + int(5e9)
    p = grid.p.copy()
    p[b] += [0.02, -0.03, 0.04]
    q = grid.q.copy()
    q[b] = so3.quat_multiply(so3.rotvec_to_quat(np.array([0.0, 0.0, np.deg2rad(0.1)])), q[b])
    assoc = associate(F, PoseInterpolator(PoseSamples(grid.t_ns, p, q)), ls.MOUNT, Config().lidar)
    _check_grouping(assoc, maj, F, names)
    assert len(assoc) > 0.85 * len(F)


def test_reject_outliers_and_plane_map() -> None:
    tp, grid, F, maj, names = ls.two_passes()
    assoc = associate(F, PoseInterpolator(grid), ls.MOUNT, Config().lidar)
    r = np.zeros((len(assoc), 3))
    # outliers in the largest plane; and all of pass B's rows of the curb plane
    big = int(np.argmax(assoc.planes.n_features))
    rows_big = np.flatnonzero(assoc.plane == big)[:5]
    r[rows_big, 1] = 7.0
    curb = [p for p in range(len(assoc.planes)) if names[maj[assoc.feature[assoc.plane == p][0]]] == "curb"][0]
    in_curb = assoc.plane == curb
    r[in_curb & (F.segment[assoc.feature] >= 2), 0] = 9.0
    r[in_curb & (F.segment[assoc.feature] == 1), 0] = 9.0  # only segment 0 left: < 2 segments
    new, pmap, kept = reject_outliers(assoc, F, r, k_sigma=5.0, min_segments=2)
    assert np.array_equal(assoc.feature[kept], new.feature)
    assert pmap[curb] == -1 and pmap[big] >= 0
    assert len(new) == len(assoc) - 5 - int(in_curb.sum())
    assert not np.isin(assoc.feature[rows_big], new.feature).any()
    kept = pmap >= 0
    np.testing.assert_array_equal(new.planes.c0, assoc.planes.c0[kept])
    np.testing.assert_array_equal(np.sort(np.unique(new.plane)), np.arange(int(kept.sum())))
    assert new.planes.n_features[pmap[big]] == assoc.planes.n_features[big] - 5
    with pytest.raises(DataError):
        reject_outliers(assoc, F, r[:-1], k_sigma=5.0)


def test_fit_planes_recovers_a_known_plane() -> None:
    rng = np.random.default_rng(3)
    n_true = np.array([0.2, -0.3, 0.93])
    n_true /= np.linalg.norm(n_true)
    k1, k2 = in_plane_axes(n_true[None])
    c_true = np.array([5.0, -2.0, 1.0])
    m = 200
    uv = rng.uniform(-5, 5, (m, 2))
    c = c_true + uv[:, :1] * k1 + uv[:, 1:] * k2 + rng.normal(0, 0.001, (m, 1)) * n_true
    tilt = rng.normal(0, 0.001, (m, 2))
    n = n_true + tilt[:, :1] * k1 + tilt[:, 1:] * k2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    grp = np.zeros(m, np.int64)
    c0, n0 = fit_planes(c, n, np.full(m, 1e6), np.full(m, 1e6), grp, 1)
    assert np.degrees(np.arccos(n0[0] @ n_true)) < 0.01
    assert abs((c0[0] - c_true) @ n_true) < 3e-4


def test_georeference_features_empty() -> None:
    from kls_fusion.lidar.features import PlaneFeatures

    tp, grid, F, maj, names = ls.two_passes()
    c, n = georeference_features(PlaneFeatures.empty(), PoseInterpolator(grid), ls.MOUNT)
    assert c.shape == (0, 3) and n.shape == (0, 3)
    assoc = associate(PlaneFeatures.empty(), PoseInterpolator(grid), ls.MOUNT, Config().lidar)
    assert len(assoc) == 0 and len(assoc.planes) == 0


def test_chain_segments_features_association_residuals() -> None:
    """What the pipeline does: encoder -> segments -> per-segment features -> object planes -> plane rows."""
    from kls_fusion.estimation.residuals.plane_residuals import PlaneRows, evaluate_plane_rows
    from kls_fusion.lidar.features import PlaneFeatures, extract_features
    from kls_fusion.lidar.segments import make_segments, split_by_segment
    from kls_fusion.types import Scan

    cfg = Config().lidar
    motion = ls.Motion()
    sc, hit, names = ls.scan(motion, 0.0, 2.5, line_rate=100.0, points_per_line=1500, seed=3)
    # PointCloud2-like messages of 0.1 s
    msg = (sc.t_ns - sc.t_ns[0]) // 100_000_000
    scans = [sc.select(msg == k) for k in range(int(msg.max()) + 1)]
    segments = make_segments(motion.frame_angles(-0.1, 2.6), cfg)
    traj = PoseInterpolator(motion.samples(-0.5, 3.0, 1000.0))
    feats = []
    for sid, seg_scan in split_by_segment(iter(scans), segments):
        assert isinstance(seg_scan, Scan)
        f, _ = extract_features(seg_scan, traj, ls.MOUNT, cfg, segment=sid)
        feats.append(f)
    F = PlaneFeatures.concat(feats)
    assert len(np.unique(F.segment)) >= 2
    assoc = associate(F, traj, ls.MOUNT, cfg)
    assert len(assoc) > 0.8 * len(F)
    rows = PlaneRows.from_association(F, assoc)
    R, p = traj.pose_at(rows.t_ns)
    res = evaluate_plane_rows(rows, R, p, ls.MOUNT.M_imu_scanner, ls.MOUNT.l_imu_scanner, np.zeros((len(assoc.planes), 3)),
                              v_map_imu=traj.velocity_at(rows.t_ns))
    # with the true trajectory the whitened residuals are of unit size (object planes fitted, not true)
    rms = np.sqrt(np.mean(res.r**2, axis=0))
    assert np.all(rms < 2.0) and np.all(rms[1:] > 0.7), rms
    kept, pmap, _ = reject_outliers(assoc, F, res.r, k_sigma=cfg.adjustment.reject_sigma, min_segments=cfg.matching.min_segments)
    assert len(kept) > 0.97 * len(assoc)


def test_curved_road_is_split_into_planes_that_fit() -> None:
    from kls_fusion.lidar.correspondences import group_features

    cfg = Config().lidar
    gx, gy = np.meshgrid(np.arange(-30.0, 30.5, 1.0), np.arange(-3.0, 3.5, 1.0), indexing="ij")
    x, y = gx.ravel(), gy.ravel()
    radius = 300.0  # a crest: 1.5 m sag at 30 m, slope 5.7 deg at the ends
    c = np.stack([x, y, -(x**2) / (2 * radius)], 1)
    n = np.stack([x / radius, np.zeros_like(x), np.ones_like(x)], 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    c = np.vstack([c, c + [0.0, 0.0, 0.01]])  # two passes, the second 1 cm higher
    n = np.vstack([n, n])
    seg = np.r_[np.zeros(x.size, np.int64), np.ones(x.size, np.int64)]
    w = np.full(c.shape[0], 1e6)
    lab = group_features(c, n, w, w, seg, cfg)
    G = int(lab.max()) + 1
    assert 2 <= G < c.shape[0] // 10  # split, but into a few large planes
    c0, n0 = fit_planes(c, n, w, w, lab, G)
    dist = np.abs(np.einsum("ij,ij->i", c - c0[lab], n0[lab]))
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, n0[lab]), -1, 1)))
    assert dist.max() <= cfg.matching.max_distance and ang.max() <= cfg.matching.max_angle_deg
    # every group holds both passes
    both = np.bincount(lab, weights=seg, minlength=G) > 0
    assert both[np.bincount(lab, minlength=G) > 2].all()
