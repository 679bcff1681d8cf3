"""The simulated scene: determinism, labels, geometry and exact ray casting."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.sim.dataset import cached_scene
from kls_fusion.sim.scene import CLASS_ID, CLASS_NAMES, RayCaster, build_scene, scene_layout

SEED = 4  # the scene of test_sim_dataset (built once per process)


@pytest.fixture(scope="module")
def scene():
    return cached_scene(SEED)


def test_deterministic_from_seed(scene):
    again = build_scene(SEED)
    assert np.array_equal(again.vertices, scene.vertices) and np.array_equal(again.triangles, scene.triangles)
    assert np.array_equal(again.class_id, scene.class_id) and np.array_equal(again.surface_id, scene.surface_id)
    other = scene_layout(SEED + 1)
    assert other.terrain != scene.layout.terrain
    assert scene_layout(SEED) == scene.layout


def test_extent_content_and_labels(scene):
    n = len(scene)
    assert scene.class_id.shape == scene.planar.shape == scene.surface_id.shape == (n,)
    assert scene.class_id.min() >= 0 and scene.class_id.max() < len(CLASS_NAMES)
    lo, hi = scene.vertices.min(axis=0), scene.vertices.max(axis=0)
    assert 250 < hi[0] - lo[0] < 400 and 200 < hi[1] - lo[1] < 350  # ~ 200 m x 300 m residential area
    counts = scene.class_counts()
    for name in CLASS_NAMES:
        assert counts[name] > 0, name
    # the clutter is non-planar and has no surface id; built surfaces are planar
    cid, planar = scene.class_id, scene.planar
    for name in ("vegetation", "trunk", "pole"):
        assert not planar[cid == CLASS_ID[name]].any(), name
    veg = cid == CLASS_ID["vegetation"]
    assert np.all(scene.surface_id[veg] == -1)
    for name in ("road", "sidewalk", "curb", "facade", "window", "roof", "fence", "car"):
        assert planar[cid == CLASS_ID[name]].all(), name
    # many houses with chimneys (a chimney box has 10 triangles), curbs of 10-15 cm
    assert counts["chimney"] // 10 >= 50
    assert all(0.10 <= b.curb_height <= 0.15 for b in scene.layout.blocks)
    # vegetation: many small triangles (circumradius 8-20 cm)
    tv = scene.vertices[scene.triangles[veg]]
    edge = np.linalg.norm(tv[:, 1] - tv[:, 0], axis=1)
    assert veg.sum() > 100_000 and np.percentile(edge, 99) < 0.4


def test_built_surfaces_are_planar_and_terrain_is_locally_planar(scene):
    keep = scene.planar & (scene.surface_id >= 0)
    terrain = np.isin(scene.class_id, [CLASS_ID["ground"], CLASS_ID["road"], CLASS_ID["sidewalk"]])
    sid = scene.surface_id[keep & ~terrain]
    tri = np.flatnonzero(keep & ~terrain)
    order = np.argsort(sid, kind="stable")
    sid, tri = sid[order], tri[order]
    first = np.flatnonzero(np.r_[True, sid[1:] != sid[:-1]])
    # plane of each surface from its first triangle; every vertex of the surface lies on it
    normals = scene.triangle_normals()
    n_s = np.repeat(normals[tri[first]], np.diff(np.r_[first, tri.size]), axis=0)
    v0 = np.repeat(scene.vertices[scene.triangles[tri[first], 0]], np.diff(np.r_[first, tri.size]), axis=0)
    d = np.einsum("nij,nj->ni", scene.vertices[scene.triangles[tri]] - v0[:, None, :], n_s)
    assert np.abs(d).max() < 1e-9
    assert first.size > 2000  # many planar surfaces
    # terrain: curvature small enough that 5 m patches are planar to < 1 mm
    lay = scene.layout
    x, y = np.meshgrid(np.linspace(-30, 280, 60), np.linspace(-30, 205, 60))
    h = 1.0
    zxx = (lay.terrain_z(x + h, y) - 2 * lay.terrain_z(x, y) + lay.terrain_z(x - h, y)) / h**2
    zyy = (lay.terrain_z(x, y + h) - 2 * lay.terrain_z(x, y) + lay.terrain_z(x, y - h)) / h**2
    assert max(np.abs(zxx).max(), np.abs(zyy).max()) * 5.0**2 / 8 < 1e-3
    road = scene.triangles[scene.class_id == CLASS_ID["road"]].ravel()
    v = scene.vertices[road]
    assert np.allclose(v[:, 2], lay.terrain_z(v[:, 0], v[:, 1]), atol=1e-12)


def test_ray_casting_is_exact_in_float64(scene):
    """Rays aimed at random points of large triangles come back with the exact float64 range."""
    rng = np.random.default_rng(0)
    caster = RayCaster.for_scene(scene)
    assert RayCaster.for_scene(scene) is caster
    normals = scene.triangle_normals()
    tv = scene.vertices[scene.triangles]
    area = 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)
    cand = np.flatnonzero(scene.planar & (area > 2.0))
    pick = rng.choice(cand, 3000)
    a, b = rng.uniform(0.05, 0.9, (2, pick.size))
    swap = a + b > 0.95
    a[swap], b[swap] = 0.95 - b[swap], 0.95 - a[swap]
    target = tv[pick, 0] + a[:, None] * (tv[pick, 1] - tv[pick, 0]) + b[:, None] * (tv[pick, 2] - tv[pick, 0])
    n = normals[pick] * np.sign(rng.uniform(-1, 1, pick.size))[:, None]
    d = n + 0.5 * rng.normal(size=(pick.size, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.3, 40.0, pick.size)
    hits = caster.cast(target + r[:, None] * d, -d, 200.0)
    same = hits.triangle == pick
    assert same.mean() > 0.5  # the others are occluded
    err = np.abs(hits.range[same] - r[same])
    assert err.max() < 1e-8  # float32 open3d alone: ~1e-5 m
    # a miss is inf / -1
    up = caster.cast(np.array([[60.0, 0.0, 200.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert up.range[0] == np.inf and up.triangle[0] == -1


def test_tree_crowns_are_partly_penetrable_volumes(scene):
    caster = RayCaster.for_scene(scene)
    veg = scene.class_id == CLASS_ID["vegetation"]
    c = scene.vertices[scene.triangles[veg]].mean(axis=1)
    # a big tree crown (leaves above 5 m): the 2-m cell with most of them; rays through its centre
    high = c[c[:, 2] - scene.layout.terrain_z(c[:, 0], c[:, 1]) > 5.0]
    cells = np.floor(high[:, :2] / 2.0).astype(int)
    uniq, counts = np.unique(cells, axis=0, return_counts=True)
    best = (uniq[np.argmax(counts)] + 0.5) * 2.0
    crown = high[np.linalg.norm(high[:, :2] - best, axis=1) < 2.0]
    centre = crown.mean(axis=0)
    rng = np.random.default_rng(1)
    az = rng.uniform(0, 2 * np.pi, 4000)
    d = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=1)
    jitter = rng.uniform(-0.5, 0.5, (az.size, 3))
    o = centre + jitter - 15.0 * d
    hits = caster.cast(o, d, 30.0)
    on_veg = hits.hit & (scene.class_id[np.maximum(hits.triangle, 0)] == CLASS_ID["vegetation"])
    depth = hits.range[on_veg]
    assert on_veg.mean() > 0.3
    assert np.std(depth) > 0.3  # returns spread through the volume, not one surface
