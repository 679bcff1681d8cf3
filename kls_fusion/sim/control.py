"""Control surfaces of the simulated scene, as a surveyor would measure them: planar patches near the path.

Patches (``size`` x ``size`` m squares) are cut from planar scene surfaces the scanner sees from the
trajectory: facades (two orientations, so they fix east and north) and road or sidewalk (height).  A
patch is kept only where it lies wholly on one surface: a 5 x 5 grid of rays cast from half a metre in
front of it must all hit that surface at half a metre, within 1 mm (no window, no edge, no occluder on the patch).
The survey error is a shift of each patch along its normal, normal with ``sigma``; the file gives
``sigma`` as the patch's 1-sigma.  Patches are spread along the path.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.sim.scene import CLASS_NAMES, RayCaster, Scene

_FACADE = CLASS_NAMES.index("facade")
_FLAT = (CLASS_NAMES.index("road"), CLASS_NAMES.index("sidewalk"))


@dataclass(frozen=True)
class ControlPatch:
    """id; outline (4, 3) map ENU m as surveyed (with the survey error); normal (3,); sigma m;
    true_offset_error m (the survey error along the normal); kind "facade" | "ground"."""

    id: str
    outline: np.ndarray
    normal: np.ndarray
    sigma: float
    true_offset_error: float
    kind: str


def _axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane axes: for a wall horizontal + vertical, for ground east + north-ish."""
    up = np.array([0.0, 0.0, 1.0])
    a = np.cross(up, n) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0]) - n[0] * n
    a /= np.linalg.norm(a)
    return a, np.cross(n, a)


def _patch_ok(caster: RayCaster, scene: Scene, centre: np.ndarray, n: np.ndarray, size: float, surface: int) -> bool:
    a, b = _axes(n)
    g = np.linspace(-0.5, 0.5, 5) * size
    pts = centre + g[:, None, None] * a + g[None, :, None] * b
    origins = pts.reshape(-1, 3) + 0.5 * n
    hits = caster.cast(origins, np.tile(-n, (len(origins), 1)), max_range=1.0)
    if not hits.hit.all():
        return False
    return bool(np.all(scene.surface_id[hits.triangle] == surface) and np.all(np.abs(hits.range - 0.5) < 1e-3))


def _first_valid(pool: np.ndarray, kind: str, lo: int, hi: int, along: np.ndarray, nrm: np.ndarray, cen: np.ndarray,
                 p: np.ndarray, scene: Scene, caster: RayCaster, size: float, used: set[int],
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(centre, normal facing the path, surface id) of the first valid patch among ``pool``'s triangles
    beside path samples lo..hi, or None."""
    pool = pool[(along[pool] >= lo) & (along[pool] <= hi)]
    for t in rng.permutation(pool)[:200]:
        s = int(scene.surface_id[t])
        if s in used:
            continue
        n = nrm[t]
        if kind == "ground":
            n = n if n[2] > 0 else -n
        elif n[:2] @ (p[along[t], :2] - cen[t, :2]) < 0:  # the side the scanner sees
            n = -n
        if _patch_ok(caster, scene, cen[t], n, size, s):
            return cen[t], n, s
    return None


def control_surfaces(scene: Scene, path: np.ndarray, *, count: int = 5, size: float = 2.0, sigma: float = 0.003,
                     max_distance: float = 12.0, seed: int = 1) -> list[ControlPatch]:
    """``count`` patches near ``path`` ((k, 3) positions in map ENU along the run; module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 77]))
    tv = scene.vertices[scene.triangles]
    cen = tv.mean(axis=1)
    nrm = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    area = 0.5 * np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(2 * area, 1e-300)[:, None]
    planar = scene.planar & (scene.surface_id >= 0) & (area > 1e-3)
    p = np.asarray(path, dtype=float)
    from scipy.spatial import cKDTree

    tree = cKDTree(p[:, :2])
    dist, along = tree.query(cen[:, :2])
    cand = np.flatnonzero(planar & (dist < max_distance) & (dist > 2.0))
    kinds = {"ground": cand[np.isin(scene.class_id[cand], _FLAT) & (np.abs(nrm[cand, 2]) > 0.99)]}
    fac = cand[(scene.class_id[cand] == _FACADE) & (np.abs(nrm[cand, 2]) < 0.05)]
    east = np.abs(nrm[fac, 0]) > np.abs(nrm[fac, 1])
    kinds["facade_ew"], kinds["facade_ns"] = fac[east], fac[~east]
    caster = RayCaster.for_scene(scene)
    order = ["facade_ew", "facade_ns", "ground"]
    out: list[ControlPatch] = []
    used_surfaces: set[int] = set()
    # spread: the path split into count sections, each patch from the next section in turn
    sections = np.array_split(np.arange(len(p)), max(count, 1))
    for i in range(count):
        lo, hi = sections[i][0], sections[i][-1]
        # the section's preferred kind first, then the others (a street may have facades of one orientation)
        for kind in order[i % len(order):] + order[:i % len(order)]:
            patch = _first_valid(kinds[kind], kind, lo, hi, along, nrm, cen, p, scene, caster, size, used_surfaces,
                                 rng)
            if patch is not None:
                c, n, s = patch
                a, b = _axes(n)
                err = float(rng.normal(0.0, sigma))
                corners = np.array([c + 0.5 * size * (sa * a + sb * b)
                                    for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]) + err * n
                out.append(ControlPatch(f"{kind.split('_')[0]}-{len(out) + 1}", corners, n, sigma, err,
                                        "ground" if kind == "ground" else "facade"))
                used_surfaces.add(s)
                break
    return out


def write_control_geojson(path: str | Path, patches: list[ControlPatch], frame: LocalFrame) -> Path:
    """The patches as a GeoJSON FeatureCollection in WGS84 with ellipsoidal heights (EPSG:4979), each
    ring counter-clockwise seen from its normal's side (the sense :func:`kls_fusion.io.control.fit_plane`
    reads)."""
    feats = []
    for q in patches:
        ring = q.outline
        if np.cross(ring[1] - ring[0], ring[2] - ring[0]) @ q.normal < 0:
            ring = ring[::-1]
        lla = frame.enu_to_lla(ring)
        coords = [[float(v[1]), float(v[0]), float(v[2])] for v in lla]
        feats.append({"type": "Feature", "properties": {"id": q.id, "sigma": q.sigma, "kind": q.kind},
                      "geometry": {"type": "Polygon", "coordinates": [coords + [coords[0]]]}})
    doc = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "EPSG:4979"}},
           "features": feats}
    out = Path(path)
    out.write_text(json.dumps(doc, indent=1))
    return out
