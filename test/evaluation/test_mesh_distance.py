"""Exact point-to-mesh distances, on slivers in particular (DESIGN.md pitfall)."""
from __future__ import annotations

import numpy as np
import pytest
from support.meshes import box_mesh

from kls_fusion.errors import DataError
from kls_fusion.evaluation.mesh_distance import (
    MeshDistance,
    closest_point_and_region,
    evaluate_mesh_distances,
    point_triangle_distance,
    sample_mesh_surface,
    triangle_shape,
)

E0 = np.array([512_000.0, 5_401_000.0, 300.0])


def _join(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    V, F, off = [], [], 0
    for P, T in parts:
        V.append(P)
        F.append(T + off)
        off += len(P)
    return np.concatenate(V), np.concatenate(F)


def _brute_force(q: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    best = np.full(len(q), np.inf)
    for a, b, c in V[F]:
        k = len(q)
        best = np.minimum(best, point_triangle_distance(q, np.broadcast_to(a, (k, 3)), np.broadcast_to(b, (k, 3)),
                                                        np.broadcast_to(c, (k, 3))))  # fmt: skip
    return best


def test_closest_point_satisfies_the_projection_conditions() -> None:
    """q is the closest point of a convex set iff q is in T and (p - q).(v - q) <= 0 for its vertices."""
    rng = np.random.default_rng(0)
    n = 20_000
    a = rng.normal(size=(n, 3))
    b = a + rng.normal(size=(n, 3)) * rng.choice([1.0, 30.0], (n, 1))
    c = a + rng.normal(size=(n, 3)) * rng.choice([1.0, 1e-3], (n, 1))  # many slivers
    p = a + rng.normal(size=(n, 3)) * 3.0
    q, region = closest_point_and_region(p, a, b, c)
    scale = np.max(np.linalg.norm(np.stack([b - a, c - a, p - a]), axis=-1), axis=0)
    for v in (a, b, c):
        assert np.all(np.einsum("ij,ij->i", p - q, v - q) <= 1e-9 * scale**2)
    # q inside the triangle: barycentric coordinates in [0, 1]
    nrm = np.cross(b - a, c - a)
    area2 = np.einsum("ij,ij->i", nrm, nrm)
    lam_b = np.einsum("ij,ij->i", np.cross(q - a, c - a), nrm) / area2
    lam_c = np.einsum("ij,ij->i", np.cross(b - a, q - a), nrm) / area2
    ok = area2 > 1e-6
    assert np.all(lam_b[ok] > -1e-6) and np.all(lam_c[ok] > -1e-6) and np.all(lam_b[ok] + lam_c[ok] < 1 + 1e-6)
    assert set(np.unique(region)) <= set(range(7)) and (region == 0).any() and (region == 6).any()


def _curb() -> tuple[np.ndarray, np.ndarray]:
    """A 48 m x 0.12 m vertical curb face (y = 0, normal -y) from two slivers, at UTM-sized coordinates."""
    V = E0 + np.array([[0, 0, 0], [48, 0, 0], [48, 0, 0.12], [0, 0, 0.12]], dtype=float)
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def _rectangle_distance(q: np.ndarray) -> np.ndarray:
    """Analytic signed distance to the curb rectangle x in [0, 48], z in [0, 0.12] at y = 0 (normal -y)."""
    local = q - E0
    nearest = np.column_stack([np.clip(local[:, 0], 0, 48), np.zeros(len(q)), np.clip(local[:, 2], 0, 0.12)])
    return np.where(local[:, 1] > 0, -1.0, 1.0) * np.linalg.norm(local - nearest, axis=1)


def test_curb_sliver_is_exact_where_open3d_is_not() -> None:
    import open3d as o3d

    V, F = _curb()
    rng = np.random.default_rng(1)
    n = 50_000
    q = E0 + np.column_stack([rng.uniform(-0.5, 48.5, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.32, n)])
    truth = _rectangle_distance(q)
    md = MeshDistance(V, F)
    res = md.query(q)
    assert md.n_slivers == 2
    assert np.abs(res.distance - truth).max() < 1e-6
    near = np.abs(truth) <= 0.25
    assert np.abs(res.distance[near] - truth[near]).max() < 1e-9
    # the raw open3d query on the same face is off by millimetres to centimetres
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((V - V[0]).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    raw = scene.compute_closest_points(o3d.core.Tensor((q - V[0]).astype(np.float32)))["points"].numpy()
    raw_err = np.abs(np.linalg.norm(q - V[0] - raw, axis=1) - np.abs(truth))
    assert raw_err.max() > 1e-3


def _street() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground slab, curb, a house (good triangles and slivers), a thin pole; planar mask: pole = clutter."""
    V, F = _join([box_mesh([0, 0, -0.5], [60, 8, 0]), box_mesh([0, 8, -0.5], [60, 8.2, 0.12]),
                  box_mesh([10, 9, 0], [20, 15, 8]), box_mesh([5, 3, 0], [5.05, 3.04, 2.5])])  # fmt: skip
    planar = np.ones(len(F), dtype=bool)
    planar[36:48] = False
    return V + E0, F, planar


def test_scene_matches_brute_force_within_max_distance() -> None:
    V, F, _ = _street()
    md = MeshDistance(V, F, max_distance=0.25)
    assert md.n_slivers > 0 and len(F) - md.n_slivers > 0
    rng = np.random.default_rng(2)
    # points near the surfaces (sampled on them, pushed off) and anywhere in the volume
    on = sample_mesh_surface(V, F, 20.0, seed=3)
    near = on + rng.normal(0, 0.08, on.shape)
    anywhere = E0 + np.column_stack([rng.uniform(-1, 61, 5000), rng.uniform(-1, 16, 5000), rng.uniform(-0.6, 9, 5000)])
    q = np.concatenate([near, anywhere])
    res = md.query(q, chunk=4096)
    best = _brute_force(q, V, F)
    within = best <= 0.25
    assert within.sum() > 1000
    assert np.abs(np.abs(res.distance[within]) - best[within]).max() < 1e-9
    # beyond max_distance: open3d's choice among slivers, recomputed exactly -> close, an upper bound
    assert np.all(np.abs(res.distance) >= best - 1e-9)
    assert np.abs(np.abs(res.distance) - best).max() < 1e-2


def test_sign_outside_positive_inside_negative_on_a_closed_box() -> None:
    V, F = box_mesh([0, 0, 0], [4, 3, 0.1])  # a slab: the long faces are slivers
    V = V + E0
    rng = np.random.default_rng(4)
    q = E0 + rng.uniform([-0.2, -0.2, -0.2], [4.2, 3.2, 0.3], (20_000, 3))
    res = MeshDistance(V, F).query(q)
    local = q - E0
    inside = np.all((local > [0, 0, 0]) & (local < [4, 3, 0.1]), axis=1)
    outside_d = np.linalg.norm(np.maximum(np.maximum([0, 0, 0] - local, local - [4, 3, 0.1]), 0), axis=1)
    inside_d = np.min(np.concatenate([local, [4, 3, 0.1] - local], axis=1), axis=1)
    truth = np.where(inside, -inside_d, outside_d)
    np.testing.assert_allclose(res.distance, truth, atol=1e-9)


def test_planar_mask_and_offset_mean() -> None:
    V, F, planar = _street()
    md = MeshDistance(V, F, planar=planar)
    rng = np.random.default_rng(5)
    pts = sample_mesh_surface(V, F, 20.0, seed=6)
    # push every point 1 cm out of the surface along its triangle normal
    res0 = md.query(pts)
    tri = res0.triangle
    a, b, c = (V[F[tri, k]] for k in range(3))
    nrm = np.cross(b - a, c - a)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    ev = pts + 0.01 * nrm + rng.normal(0, 0.002, (len(pts), 1)) * nrm
    res = evaluate_mesh_distances(ev, md)
    assert res.stats["all"].mean == pytest.approx(0.01, abs=3e-4)
    pmask = res.extra["planar_mask"]
    assert np.array_equal(pmask, planar[md.query(ev).triangle])
    assert res.extra["planar_stats"]["all"]["n"] == int(pmask.sum()) < len(ev)
    with pytest.raises(DataError, match="does not overlap the mesh"):
        evaluate_mesh_distances(ev + [0.0, 0.0, 100.0], md)


def test_sampling_density_and_triangle_shape() -> None:
    V, F = box_mesh([0, 0, 0], [2, 3, 4])
    area, longest, aspect = triangle_shape(V, F)
    assert area.sum() == pytest.approx(2 * (6 + 8 + 12))
    assert np.all(aspect >= 1.0) and longest.max() == pytest.approx(5.0)
    pts = sample_mesh_surface(V, F, 500.0, seed=7)
    assert len(pts) == pytest.approx(52 * 500, rel=0.01)
    assert np.abs(MeshDistance(V, F).query(pts).distance).max() < 1e-12
    half = sample_mesh_surface(V, F, 500.0, bounds=np.array([[-1, -1, -1], [3, 4, 2]]), seed=8)
    assert np.all(half[:, 2] <= 2) and len(half) == pytest.approx(500 * (6 + 20), rel=0.03)  # floor + lower sides
    with pytest.raises(DataError, match="needs"):
        sample_mesh_surface(V, F, 500.0, max_points=100)


def test_bad_meshes() -> None:
    V, F = box_mesh([0, 0, 0], [1, 1, 1])
    with pytest.raises(DataError, match="out of range"):
        MeshDistance(V, F + 10)
    with pytest.raises(DataError, match="planar mask"):
        MeshDistance(V, F, planar=np.ones(3, bool))
    # a degenerate triangle is ignored, the others still answer
    md = MeshDistance(np.vstack([V, [[5, 5, 5]]]), np.vstack([F, [[8, 8, 8]]]))
    assert md.n_degenerate == 1
    assert md.query(np.array([[0.5, 0.5, 2.0]])).distance[0] == pytest.approx(1.0)
