"""Plane features: true normals within their sigma, curb and chimney found, tree and fence rejected."""
from __future__ import annotations

import numpy as np

from kls_fusion.config import Config, replace
from kls_fusion.lidar.features import PlaneFeatures, detect_planes, footprint_sigma
from kls_fusion.lidar.georeference import georeference_vectors
from kls_fusion.sim import lidar_synth as ls

BIG = ("road", "sidewalk", "facade", "wall")


def _map_features(feats: PlaneFeatures, traj):  # type: ignore[no-untyped-def]
    return georeference_vectors(feats.t_ns, feats.c_scanner, feats.n_scanner, traj, ls.MOUNT)


def test_large_plane_normals_and_offsets_within_their_sigma() -> None:
    sc, hit, names, traj, feats, planes = ls.one_segment()
    maj, purity = ls.majority(hit, planes.labels, len(feats), len(names))
    rects = {r.name: r for r in ls.street_scene()}
    c_map, n_map = _map_features(feats, traj)
    z_tilt, z_off = [], []
    for name in BIG:
        sel = maj == names.index(name)
        assert sel.sum() >= 40, name
        n_true = rects[name].normal
        n_est = n_map[sel] * np.sign(n_map[sel] @ n_true)[:, None]
        e1 = np.einsum("ij,ij->i", n_est - n_true, _rot(feats.e1_scanner[sel], feats.t_ns[sel], traj))
        e2 = np.einsum("ij,ij->i", n_est - n_true, _rot(feats.e2_scanner[sel], feats.t_ns[sel], traj))
        z_tilt.append(np.concatenate([e1 / feats.sigma_tilt[sel, 0], e2 / feats.sigma_tilt[sel, 1]]))
        off = (c_map[sel] - np.asarray(rects[name].c)) @ n_true
        # the simulator has no beam footprint: compare with the point-scatter part l3/N of sigma_d
        z_off.append(off / np.sqrt(feats.eigenvalues[sel, 2] / feats.n_points[sel]))
    z_tilt = np.concatenate(z_tilt)
    z_off = np.concatenate(z_off)
    # normalized errors: about unit RMS (the covariance model is honest), no gross outliers
    assert 0.7 < np.sqrt(np.mean(z_tilt**2)) < 1.4
    assert 0.7 < np.sqrt(np.mean(z_off**2)) < 1.5
    assert np.mean(np.abs(z_tilt) > 4.0) < 0.01 and np.abs(z_tilt).max() < 6.0
    assert np.all(feats.sigma_d**2 >= feats.eigenvalues[:, 2] / feats.n_points)
    big = np.isin(maj, [names.index(n) for n in BIG])
    assert np.median(purity[big]) == 1.0 and np.mean(purity[big] > 0.95) > 0.97


def _rot(v_scanner: np.ndarray, t_ns: np.ndarray, traj) -> np.ndarray:  # type: ignore[no-untyped-def]
    _, v = georeference_vectors(t_ns, np.zeros_like(v_scanner), v_scanner, traj, ls.MOUNT)
    return v


def test_curb_and_chimney_side_are_found() -> None:
    sc, hit, names, traj, feats, planes = ls.one_segment()
    maj, purity = ls.majority(hit, planes.labels, len(feats), len(names))
    rects = {r.name: r for r in ls.street_scene()}
    _, n_map = _map_features(feats, traj)
    curb = maj == names.index("curb")
    ang = np.degrees(np.arccos(np.clip(np.abs(n_map[curb] @ rects["curb"].normal), 0, 1)))
    assert curb.sum() >= 5 and np.median(ang) < 1.0 and ang.max() < 3.0  # 12 cm high face
    assert np.all(feats.cell_size[curb] <= 0.5)  # found in the split cells
    for side in ("chimney_xm", "chimney_ym"):  # the two 0.6 m sides the scanner sees
        sel = maj == names.index(side)
        assert sel.sum() >= 1, side
        ang = np.degrees(np.arccos(np.clip(np.abs(n_map[sel] @ rects[side].normal), 0, 1)))
        assert ang.min() < 0.5, side


def test_tree_and_fence_yield_no_features() -> None:
    sc, hit, names, traj, feats, planes = ls.one_segment()
    for name in ("tree", "fence"):
        pts = hit == names.index(name)
        assert pts.sum() > 300, name  # they are in the data
        assert np.mean(planes.labels[pts] >= 0) < 0.02, name  # stray points at most, no feature of them
    maj, _ = ls.majority(hit, planes.labels, len(feats), len(names))
    assert not np.isin(maj, [names.index("tree"), names.index("fence")]).any()
    # without the solidity test the see-through fence would give features: the test matters
    loose = replace(Config(), lidar={"features.min_solidity": 0.0}).lidar
    xm = ls.MOUNT
    from kls_fusion.lidar.features import extract_features

    _, pl = extract_features(sc, traj, xm, loose)
    assert np.mean(pl.labels[hit == names.index("fence")] >= 0) > 0.05


def test_features_are_consistent_in_the_scanner_frame() -> None:
    sc, hit, names, traj, feats, planes = ls.one_segment()
    c_map, n_map = _map_features(feats, traj)
    # eq. 2.6 at the feature time reproduces the map-frame centroid and (up to sign) normal
    np.testing.assert_allclose(c_map, planes.centre, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n_map, planes.normal)), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", feats.n_scanner, feats.c_scanner) < 0.0)  # towards the scanner
    np.testing.assert_allclose(np.linalg.norm(feats.n_scanner, axis=1), 1.0, atol=1e-12)
    ev = feats.eigenvalues
    assert np.all(ev[:, 0] >= ev[:, 1]) and np.all(ev[:, 1] >= 0.05 * ev[:, 0])
    assert np.all(feats.n_points >= Config().lidar.features.min_points)
    assert np.all((feats.t_ns >= sc.t_ns.min()) & (feats.t_ns <= sc.t_ns.max()))
    assert np.all(feats.segment == 0)
    # the feature time is the mean time of its points, to the nanosecond (epoch 1.7e18 ns)
    for i in range(0, len(feats), 37):
        dt = (sc.t_ns[planes.labels == i] - ls.T0_NS).mean()
        assert abs(int(feats.t_ns[i] - ls.T0_NS) - dt) <= 1.0
    C = feats.normal_covariance_scanner()
    np.testing.assert_allclose(np.einsum("nij,nj->ni", C, feats.n_scanner), 0.0, atol=1e-12)
    # each labelled point is within a few sigma of its plane
    lab = planes.labels
    sel = lab >= 0
    from kls_fusion.lidar.georeference import georeference

    X = georeference(sc.t_ns[sel], sc.xyz[sel], traj, ls.MOUNT)
    d = np.einsum("ij,ij->i", X - planes.centre[lab[sel]], planes.normal[lab[sel]])
    band = planes.thickness[lab[sel]]
    assert np.mean(np.abs(d) <= 2.5 * band) > 0.99 and np.all(np.abs(d) <= 4.0 * band)


def _raster_plane(origin, u, v, nu: int, nv: int, step: float, noise: float, rng) -> np.ndarray:  # type: ignore[no-untyped-def]
    a, b = np.meshgrid(np.arange(nu) * step, np.arange(nv) * step, indexing="ij")  # lines along v
    pts = np.asarray(origin) + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    n = np.cross(u, v)
    return pts + rng.normal(0.0, noise, (pts.shape[0], 1)) * n


def test_detect_planes_two_faces_of_a_corner_and_a_random_volume() -> None:
    rng = np.random.default_rng(7)
    ex, ey, ez = np.eye(3)
    wall = _raster_plane([10.02, 20.03, 0.01], ey, ez, 40, 40, 0.024, 0.002, rng)  # x = 10.02 face
    floor = _raster_plane([10.02, 20.03, 0.01], ex, ey, 40, 40, 0.024, 0.002, rng)  # z = 0.01 face
    blob = np.array([13.0, 23.0, 3.0]) + rng.uniform(-0.5, 0.5, (1500, 3))
    X = np.vstack([wall, floor, blob])
    t = np.arange(X.shape[0], dtype=np.int64) * 1000  # acquisition order = raster order
    pl = detect_planes(X, t, Config().lidar)
    assert len(pl) >= 2
    assert np.all(pl.labels[-1500:] == -1)
    dots = np.abs(pl.normal @ np.eye(3).T)
    has_x = dots[:, 0] > np.cos(np.deg2rad(0.5))
    has_z = dots[:, 2] > np.cos(np.deg2rad(0.5))
    assert has_x.any() and has_z.any() and np.all(has_x | has_z)
    np.testing.assert_allclose(pl.centre[has_x, 0], 10.02, atol=0.002)
    np.testing.assert_allclose(pl.centre[has_z, 2], 0.01, atol=0.002)
    assert np.mean(pl.labels[: 2 * 1600] >= 0) > 0.9
    # a lone noisy volume: nothing
    none = detect_planes(blob, t[:1500], Config().lidar)
    assert len(none) == 0 and np.all(none.labels == -1)
    assert len(detect_planes(np.zeros((0, 3)), np.zeros(0, np.int64), Config().lidar)) == 0


def test_footprint_sigma() -> None:
    c = np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    n = np.array([[-1.0, 0.0, 0.0], [-np.cos(np.pi / 3), np.sin(np.pi / 3), 0.0]])
    s = footprint_sigma(c, n, 1e-3)
    np.testing.assert_allclose(s, [0.0, 10.0 * 0.5e-3 * np.tan(np.pi / 3)], atol=1e-15)
