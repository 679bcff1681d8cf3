"""Voxel-plane accuracy (Table 1) and precision (Table 2) on planes with known noise and offsets."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from kls_fusion.errors import DataError
from kls_fusion.evaluation.cloud_accuracy import (
    PlaneAccumulator,
    VoxelGrid,
    build_voxel_planes,
    distance_statistics,
    evaluate_accuracy,
    evaluate_precision,
    format_accuracy_table,
    format_precision_table,
    orient_normals,
    plane_distances,
)

E0 = np.array([690_000.0, 5_336_000.0, 512.0])  # UTM-sized coordinates: precision must hold there


def _scene(rng: np.random.Generator, n_per_m2: float, noise: float, offset: float = 0.0) -> np.ndarray:
    """A ground patch (z = 0.125) and a wall (x = 20.125) facing the centroid, both mid-voxel,
    away from each other (no corner voxels); ``offset`` moves both towards the viewer (+normal)."""
    ng = int(20 * 16 * n_per_m2)
    ground = np.column_stack([rng.uniform(0, 16, ng), rng.uniform(0, 20, ng), np.full(ng, 0.125 + offset)])
    nw = int(20 * 6 * n_per_m2)
    wall = np.column_stack([np.full(nw, 20.125 - offset), rng.uniform(0, 20, nw), rng.uniform(1.0, 7.0, nw)])
    pts = np.concatenate([ground, wall])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (ng, 1)), np.tile([-1.0, 0.0, 0.0], (nw, 1))])
    return E0 + pts + rng.normal(0.0, noise, len(pts))[:, None] * normals


def _trimmed_rmse_factor(lo: float, hi: float) -> float:
    """RMSE / sigma of a zero-mean Gaussian restricted to its [lo, hi] percentiles."""
    a, b = sps.norm.ppf(lo / 100), sps.norm.ppf(hi / 100)
    return float(np.sqrt(sps.truncnorm.var(a, b)))


def test_accuracy_rmse_equals_noise_and_trimmed_levels_follow_the_gaussian() -> None:
    rng = np.random.default_rng(0)
    ref = _scene(rng, 1600, 0.0005)  # ~100 points per voxel face, 0.5 mm noise
    sigma = 0.006
    ev = _scene(rng, 400, sigma)
    res = evaluate_accuracy(ev, ref)
    st = res.stats
    assert res.n_evaluated == len(ev) and res.n_skipped == 0 and res.n_nan == 0
    expected = np.sqrt(sigma**2 + 0.0005**2 / 100)
    assert st["all"].rmse == pytest.approx(expected, rel=0.02)
    assert abs(st["all"].mean) < 3e-4
    for name, lo, hi in (("2.5-97.5", 2.5, 97.5), ("5-95", 5.0, 95.0)):
        assert st[name].rmse == pytest.approx(expected * _trimmed_rmse_factor(lo, hi), rel=0.02)
        assert st[name].n == pytest.approx(len(ev) * (hi - lo) / 100, abs=2)
    # trimmed figures are nested
    assert st["all"].min <= st["2.5-97.5"].min <= st["5-95"].min < 0 < st["5-95"].max <= st["2.5-97.5"].max <= st["all"].max
    assert st["all"].rmse > st["2.5-97.5"].rmse > st["5-95"].rmse
    text = format_accuracy_table(res)
    assert "RMSE" in text and "5-95" in text


@pytest.mark.parametrize("offset", [0.02, -0.035])
def test_offset_surfaces_give_the_signed_mean(offset: float) -> None:
    rng = np.random.default_rng(1)
    ref = _scene(rng, 1600, 0.001)
    ev = _scene(rng, 300, 0.004, offset=offset)
    st = evaluate_accuracy(ev, ref).stats
    assert st["all"].mean == pytest.approx(offset, abs=5e-4)
    assert st["all"].rmse == pytest.approx(np.sqrt(offset**2 + 0.004**2), rel=0.03)
    assert st["5-95"].mean == pytest.approx(offset, abs=5e-4)


def test_precision_sd_equals_noise() -> None:
    rng = np.random.default_rng(2)
    sigma = 0.003
    ev = _scene(rng, 1600, sigma, offset=0.05)  # an offset does not change the precision
    res = evaluate_precision(ev)
    # own-plane residuals lose 3 of ~100 degrees of freedom per voxel
    assert res.stats["all"].sd == pytest.approx(sigma * np.sqrt(1 - 3 / 100), rel=0.02)
    assert abs(res.stats["all"].mean) < 1e-4
    assert res.stats["all"].sd > res.stats["2.5-97.5"].sd > res.stats["5-95"].sd
    assert "SD" in format_precision_table(res)


def test_planes_recover_tilted_plane_geometry() -> None:
    rng = np.random.default_rng(3)
    n_true = np.array([0.3, -0.2, 0.9])
    n_true /= np.linalg.norm(n_true)
    u = np.cross(n_true, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n_true, u)
    ab = rng.uniform(-5, 5, (200_000, 2))
    pts = E0 + ab[:, :1] * u + ab[:, 1:] * v
    planes = build_voxel_planes(pts, min_points=16)
    full = planes.count >= 60  # well-filled voxels
    assert np.all(np.abs(planes.normal[full] @ n_true) > 1 - 1e-9)
    assert np.all(planes.normal[:, 2] > 0)  # within 60 deg of vertical -> up
    np.testing.assert_allclose((planes.centroid - E0) @ n_true, 0.0, atol=1e-9)
    assert np.all(planes.eigenvalues[full, 0] < 1e-16)  # thickness < 1e-8 m at UTM coordinates


def test_chunked_accumulation_equals_one_pass() -> None:
    rng = np.random.default_rng(4)
    pts = _scene(rng, 200, 0.003)
    one = PlaneAccumulator(0.25)
    one.add(pts)
    a = one.finish(16)
    many = PlaneAccumulator(0.25, merge_rows=1000)
    for part in np.array_split(pts[rng.permutation(len(pts))], 17):
        many.add(part)
    b = many.finish(16)
    assert np.array_equal(a.keys, b.keys) and np.array_equal(a.count, b.count)
    np.testing.assert_allclose(b.centroid, a.centroid, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(a.normal * b.normal, axis=1)), 1.0, atol=1e-9)


def test_voxel_keys_round_trip_and_range() -> None:
    grid = VoxelGrid(np.array([-3.0, 2.0, 0.5]), 0.25)
    rng = np.random.default_rng(5)
    pts = grid.anchor + rng.uniform(-2e5, 2e5, (1000, 3))
    keys, inside = grid.keys(pts)
    assert inside.all()
    centres = grid.centres(keys)
    assert np.all(np.abs(pts - centres) <= 0.125 + 1e-9)
    far = grid.keys(np.array([[grid.anchor[0] + 3e5, 0.0, 0.0]]))[1]
    assert not far[0]


def test_empty_voxel_falls_back_to_nearest_plane_and_far_points_are_skipped() -> None:
    rng = np.random.default_rng(6)
    n = 40_000
    ref = E0 + np.column_stack([rng.uniform(0, 4, n), rng.uniform(0, 4, n), np.full(n, 0.125)])
    planes = build_voxel_planes(ref)
    q = E0 + np.array([
        [2.0, 2.0, 0.130],   # own voxel: +5 mm
        [2.0, 4.2, 0.100],   # beyond the edge (no voxel there): nearest plane, -25 mm
        [2.0, 2.0, 0.40],    # 27.5 cm above the plane: beyond max_distance -> skipped
        [9.0, 9.0, 0.125],   # far from every voxel -> skipped
        [np.nan, 0.0, 0.0],  # NaN row -> NaN
    ])  # fmt: skip
    d, idx = plane_distances(planes, q, max_distance=0.25)
    np.testing.assert_allclose(d[:2], [0.005, -0.025], atol=1e-9)
    assert np.isnan(d[2:]).all() and np.all(idx[2:] == -1)


def test_vertical_normals_face_the_viewpoints() -> None:
    s = np.sqrt(1 - 0.9**2)
    # walls on both sides of the viewer, a floor seen from above, a 53 deg slope (up), a 64 deg one (viewer)
    normal = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, -1.0], [0.8, 0, -0.6], [0.9, 0, -s]])
    centroid = np.array([[0.0, 0, 0], [10.0, 0, 0], [5.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]])
    out = orient_normals(normal, centroid, np.array([[5.0, 0.0, 1.5]]))
    np.testing.assert_allclose(out, [[1, 0, 0], [-1, 0, 0], [0, 0, 1], [-0.8, 0, 0.6], [0.9, 0, -s]])
    # several viewpoints: each wall faces its nearest one
    out = orient_normals(normal[:2], centroid[:2], np.array([[-5.0, 0, 0], [15.0, 0, 0]]))
    np.testing.assert_allclose(out, [[-1, 0, 0], [1, 0, 0]])


def test_distance_statistics_ignores_nan_and_handles_empty() -> None:
    d = np.array([np.nan, 1.0, -1.0, 2.0, np.nan], dtype=np.float32)
    st = distance_statistics(d)["all"]
    assert (st.n, st.min, st.max) == (3, -1.0, 2.0)
    assert st.rmse == pytest.approx(np.sqrt(2.0))
    assert distance_statistics(np.full(3, np.nan))["all"].n == 0


def test_bad_inputs_raise_data_errors() -> None:
    rng = np.random.default_rng(7)
    ref = _scene(rng, 400, 0.002)
    with pytest.raises(DataError, match="does not overlap"):
        evaluate_accuracy(ref + [500.0, 0.0, 0.0], ref)
    sparse = E0 + rng.uniform(0, 100, (500, 3))  # ~no voxel reaches 16 points
    with pytest.raises(DataError, match="none of its .* voxels has >= 16 points"):
        evaluate_accuracy(ref, sparse)
    with pytest.raises(DataError, match="no finite points"):
        evaluate_accuracy(np.full((10, 3), np.nan), ref)
    with pytest.raises(DataError, match="no finite points"):
        build_voxel_planes(np.full((10, 3), np.nan))


def test_nan_points_are_dropped_and_counted() -> None:
    rng = np.random.default_rng(8)
    ref = _scene(rng, 800, 0.001)
    ev = _scene(rng, 200, 0.003)
    bad = rng.choice(len(ev), 37, replace=False)
    ev[bad, 1] = np.nan
    res = evaluate_accuracy(ev, ref)
    assert res.n_nan == 37 and res.n_points == len(ev)
    assert np.isnan(res.distances[bad]).all()
    assert res.n_evaluated == len(ev) - 37
    assert "37 NaN points dropped" in format_accuracy_table(res)
    ref[:5] = np.nan
    assert evaluate_accuracy(ev, ref).extra["reference_nan"] == 5
