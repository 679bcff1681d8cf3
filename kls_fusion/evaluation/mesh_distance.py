"""Exact signed distances of points to a triangle mesh (the simulator's true surface).

open3d's ``RaycastingScene.compute_closest_points`` works in float32 and its closest-point
test loses accuracy on sliver triangles (DESIGN.md: 7 cm on a 48 m x 0.12 m curb face).
Refining slivers by longest-edge bisection does not help: a needle's small corner angle
survives every subdivision (the children of a 48 m x 0.12 m right triangle are similar
triangles of aspect 400 or 800).  So :class:`MeshDistance` splits the mesh in two:

* well-shaped triangles (aspect L^2 / (2 area) <= ``max_aspect``, L the longest edge) go
  into an open3d scene (vertices centred, float32), which then returns the right triangle
  up to float32 near-ties; the distance is recomputed exactly in float64 on the returned
  triangle *and on every triangle sharing a vertex with it* (vertices merged by exact
  coordinates first), which resolves those near-ties between neighbours;
* sliver triangles go into a second open3d scene whose (approximate) answer, recomputed
  exactly, gives every point an upper bound; and each sliver is registered in the cells of a
  uniform grid (edge ``2 * max_distance``) whose centre lies within
  ``max_distance + cell * sqrt(3) / 2`` of it (tested with the exact distance), so every
  point within ``max_distance`` of a sliver meets it among its cell's candidates; candidates
  whose plane is farther than the upper bound are pruned before the exact test.

Per point the smallest exact distance over all candidates wins.  The result is exact
(float64 Ericson closest point, face case by projection on the plane) for every point
within ``max_distance`` of the surface, up to float32 near-ties of open3d between
well-shaped triangles that share no vertex (differences of ~1e-5 m).  Farther points get
the exact distance to open3d's choice (within open3d's sliver error, only for points that
are skipped anyway).  Measured on the simulator's street scene (612 k triangles, 22 k
slivers): identical to brute force; ~85 k points/s on a shared 2-core machine.

Sign: by the chosen triangle's normal (counter-clockwise vertices = front side).  Where
several triangles tie (closest point on a shared edge or vertex, within 1e-9 m), the one
whose normal is best aligned with the offset wins, so points outside a convex box corner
are positive.  Degenerate triangles (zero area) are ignored.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.evaluation.cloud_accuracy import (
    DEFAULT_MAX_DISTANCE,
    EVAL_CHUNK,
    CloudEvaluation,
    PointSource,
    VoxelGrid,
    distance_statistics,
    finish_evaluation,
    iter_points,
)

TIE_TOLERANCE = 1e-9  # m
DEFAULT_MAX_ASPECT = 4.0


# ------------------------------------------------------------------------------ exact geometry


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def closest_point_on_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (n, 3) on triangles (a, b, c) (n, 3 each) to points p (n, 3).

    Ericson's Voronoi-region test (Real-Time Collision Detection, 5.1.5), vectorized; the
    face-interior case projects p on the plane (stable for slivers).  Degenerate triangles
    fall into an edge or vertex region, never the face case.
    """
    return closest_point_and_region(p, a, b, c)[0]


def closest_point_and_region(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """As :func:`closest_point_on_triangle`, plus the region (n,) int8: 0 face interior,
    1/2/3 vertex a/b/c, 4/5/6 edge ab/ac/bc."""
    p, a, b, c = (np.asarray(x, dtype=np.float64).reshape(-1, 3) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = p - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = p - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    q = np.empty_like(p)
    region = np.full(len(p), -1, dtype=np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Ericson's order: each test assumes the earlier ones failed
        tests = (
            (1, (d1 <= 0) & (d2 <= 0), lambda m: a[m]),
            (2, (d3 >= 0) & (d4 <= d3), lambda m: b[m]),
            (4, (vc <= 0) & (d1 >= 0) & (d3 <= 0), lambda m: a[m] + (d1[m] / (d1[m] - d3[m]))[:, None] * ab[m]),
            (3, (d6 >= 0) & (d5 <= d6), lambda m: c[m]),
            (5, (vb <= 0) & (d2 >= 0) & (d6 <= 0), lambda m: a[m] + (d2[m] / (d2[m] - d6[m]))[:, None] * ac[m]),
            (6, (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
             lambda m: b[m] + ((d4[m] - d3[m]) / ((d4[m] - d3[m]) + (d5[m] - d6[m])))[:, None] * (c[m] - b[m])),
        )  # fmt: skip
        for code, cond, value in tests:
            m = np.flatnonzero(cond & (region < 0))
            if len(m):
                q[m] = value(m)
                region[m] = code
    rest = np.flatnonzero(region < 0)
    if len(rest):
        n = np.cross(ab[rest], ac[rest])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        q[rest] = p[rest] - _dot(ap[rest], n)[:, None] * n
        region[rest] = 0
    return q, region


def point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Unsigned exact distances (n,) m of points p to triangles (a, b, c)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    return np.linalg.norm(p - closest_point_on_triangle(p, a, b, c), axis=1)


def triangle_shape(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per triangle: area (m^2), longest edge (m), aspect = longest^2 / (2 area) (inf if degenerate)."""
    A, B, C = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    longest = np.sqrt(np.max(np.stack([_sq(B - C), _sq(C - A), _sq(A - B)]), axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.where(area > 0, longest**2 / (2.0 * area), np.inf)
    return area, longest, aspect


def _sq(v: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", v, v)


# ------------------------------------------------------------------------------ the query object


@dataclass(frozen=True, eq=False)
class MeshQuery:
    """Per point: signed distance (n,) m (NaN for non-finite points, inf if no triangle found),
    triangle (n,) int64 index into the input mesh (-1 = none), closest (n, 3) m."""

    distance: np.ndarray
    triangle: np.ndarray
    closest: np.ndarray


def _ragged_arange(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For counts (m,): owner (N,) and local index (N,) of the concatenated ranges arange(counts[i])."""
    counts = np.asarray(counts, dtype=np.int64)
    owner = np.repeat(np.arange(len(counts)), counts)
    starts = np.cumsum(counts) - counts
    local = np.arange(int(counts.sum()), dtype=np.int64) - starts[owner]
    return owner, local


class MeshDistance:
    """Exact signed point-to-mesh distances (see the module doc).

    vertices (nv, 3) m float64, triangles (nt, 3) int (counter-clockwise = front);
    planar (nt,) bool optional per-triangle label of planar surfaces; max_distance (m): the
    distance up to which sliver triangles are searched exactly; tie_margin (m): closest points
    this near an edge of the triangle open3d returned also test its vertex neighbours.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        *,
        planar: np.ndarray | None = None,
        max_aspect: float = DEFAULT_MAX_ASPECT,
        max_distance: float = DEFAULT_MAX_DISTANCE,
        tie_margin: float = 1e-3,
        cell_budget: int = 4_000_000,
    ) -> None:
        V = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        F = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
        if len(F) == 0:
            raise DataError("mesh has no triangles")
        if F.min() < 0 or F.max() >= len(V):
            raise DataError(f"mesh triangle index out of range 0..{len(V) - 1}")
        if not np.all(np.isfinite(V)):
            raise DataError("mesh has NaN/inf vertices")
        self.planar = None if planar is None else np.asarray(planar).astype(bool).reshape(-1)
        if self.planar is not None and len(self.planar) != len(F):
            raise DataError(f"planar mask has {len(self.planar)} values for {len(F)} triangles")
        self.n_triangles = len(F)
        self.max_distance = float(max_distance)
        # merge vertices with identical coordinates so that neighbours share indices
        order = np.lexsort((V[:, 2], V[:, 1], V[:, 0]))
        Vs = V[order]
        new = np.r_[True, np.any(Vs[1:] != Vs[:-1], axis=1)]
        inv = np.empty(len(V), dtype=np.int64)
        inv[order] = np.cumsum(new) - 1
        Vu = Vs[new]
        F = inv[F]
        area, longest, aspect = triangle_shape(Vu, F)
        valid = area > 0
        self.n_degenerate = int(np.count_nonzero(~valid))
        self._V = Vu
        self._F = F
        self._A, self._B, self._C = (np.ascontiguousarray(Vu[F[:, k]]) for k in range(3))
        normal = np.cross(Vu[F[:, 1]] - Vu[F[:, 0]], Vu[F[:, 2]] - Vu[F[:, 0]])
        with np.errstate(invalid="ignore", divide="ignore"):
            self._normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        self._good = np.flatnonzero(valid & (aspect <= max_aspect))
        self._sliver = np.flatnonzero(valid & (aspect > max_aspect))
        self.bounds = np.array([Vu.min(axis=0), Vu.max(axis=0)])
        self._centre = 0.5 * (self.bounds[0] + self.bounds[1])
        self.tie_margin = float(tie_margin)
        self._scene: Any = None
        self._far_scene: Any = None
        if len(self._good):
            import open3d as o3d

            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(
                o3d.core.Tensor((Vu - self._centre).astype(np.float32)),
                o3d.core.Tensor(F[self._good].astype(np.uint32)),
            )
            self._build_rings()
        self._build_sliver_grid(cell_budget)

    # -- neighbour rings of the well-shaped triangles (triangles sharing a vertex)
    def _build_rings(self) -> None:
        good = self._good
        Fg = self._F[good]
        vert = Fg.reshape(-1)
        tri = np.repeat(np.arange(len(good)), 3)
        order = np.argsort(vert, kind="stable")
        vert_s, tri_s = vert[order], tri[order]
        nv = len(self._V)
        vptr = np.zeros(nv + 1, dtype=np.int64)
        np.add.at(vptr, vert_s + 1, 1)
        vptr = np.cumsum(vptr)
        # candidates of good triangle g: the good triangles incident to its 3 vertices (with
        # repeats: deduplicating costs more than the few extra exact tests of flagged points)
        deg = vptr[Fg + 1] - vptr[Fg]  # (ng, 3)
        counts = deg.sum(axis=1)
        owner, local = _ragged_arange(counts)
        cum = np.cumsum(deg, axis=1)
        which = (local[:, None] >= cum[owner]).sum(axis=1)  # vertex slot 0..2
        before = np.where(which > 0, cum[owner, np.maximum(which - 1, 0)], 0)
        v = Fg[owner, which]
        self._ring_tri = good[tri_s[vptr[v] + (local - before)]]  # mesh triangle ids, grouped by owner
        self._ring_ptr = np.r_[0, np.cumsum(counts)]

    # -- grid of sliver registrations
    def _build_sliver_grid(self, budget: int) -> None:
        self._sl_keys = np.zeros(0, dtype=np.int64)
        self._sl_tri = np.zeros(0, dtype=np.int64)
        if len(self._sliver) == 0:
            self._grid = None
            return
        cell = 2.0 * self.max_distance if self.max_distance > 0 else 0.5
        self._grid = VoxelGrid(np.floor(self.bounds[0] / cell) * cell - cell, cell)
        reach = self.max_distance + cell * np.sqrt(3.0) / 2.0
        F = self._F[self._sliver]
        A, B, C = (self._V[F[:, k]] for k in range(3))
        lo = np.floor((np.minimum(np.minimum(A, B), C) - self.max_distance - self._grid.anchor) / cell).astype(np.int64)
        hi = np.floor((np.maximum(np.maximum(A, B), C) + self.max_distance - self._grid.anchor) / cell).astype(np.int64)
        dims = hi - lo + 1
        counts = np.prod(dims, axis=1)
        keys_parts, tri_parts = [], []
        csum = np.cumsum(counts)
        start = 0
        while start < len(F):
            base = csum[start - 1] if start else 0
            stop = max(int(np.searchsorted(csum, base + budget, side="right")), start + 1)
            sel = np.arange(start, stop)
            owner, local = _ragged_arange(counts[sel])
            o = sel[owner]
            dy, dz = dims[o, 1], dims[o, 2]
            ijk = np.stack([local // (dy * dz), (local // dz) % dy, local % dz], axis=1) + lo[o]
            centre = self._grid.anchor + (ijk + 0.5) * cell
            near = point_triangle_distance(centre, A[o], B[o], C[o]) <= reach
            k, _ = self._grid.keys(centre[near])
            keys_parts.append(k)
            tri_parts.append(self._sliver[o[near]])
            start = stop
        keys = np.concatenate(keys_parts)
        tris = np.concatenate(tri_parts)
        order = np.argsort(keys, kind="stable")
        self._sl_keys, self._sl_tri = keys[order], tris[order]

    @property
    def n_slivers(self) -> int:
        return len(self._sliver)

    # -- queries
    def query(self, xyz: np.ndarray, *, chunk: int = 500_000) -> MeshQuery:
        """Signed exact distances of points (n, 3) m; see :class:`MeshQuery`."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n = len(xyz)
        dist = np.full(n, np.nan)
        tri = np.full(n, -1, dtype=np.int64)
        closest = np.full((n, 3), np.nan)
        for s in range(0, n, chunk):
            sl = slice(s, s + chunk)
            d, t, q = self._query_chunk(xyz[sl])
            dist[sl], tri[sl], closest[sl] = d, t, q
        return MeshQuery(dist, tri, closest)

    def _exact(self, p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest points (k, 3) and regions (k,) of points p (k, 3) on mesh triangles tri (k,)."""
        return closest_point_and_region(p, self._A[tri], self._B[tri], self._C[tri])

    def _edge_margin(self, q: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """In-plane distance (k,) of points q on triangles tri to the nearest edge line."""
        out = np.full(len(q), np.inf)
        for P, Q in ((self._A, self._B), (self._B, self._C), (self._C, self._A)):
            e0 = P[tri]
            e = Q[tri] - e0
            out = np.minimum(out, np.linalg.norm(np.cross(q - e0, e), axis=1) / np.linalg.norm(e, axis=1))
        return out

    def _sliver_scene(self) -> Any:
        if self._far_scene is None:
            import open3d as o3d

            self._far_scene = o3d.t.geometry.RaycastingScene()
            self._far_scene.add_triangles(
                o3d.core.Tensor((self._V - self._centre).astype(np.float32)),
                o3d.core.Tensor(self._F[self._sliver].astype(np.uint32)),
            )
        return self._far_scene

    def _query_chunk(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        import open3d as o3d

        n = len(p)
        finite = np.flatnonzero(np.all(np.isfinite(p), axis=1))
        P: list[np.ndarray] = []  # point index per candidate pair
        T: list[np.ndarray] = []  # mesh triangle per pair
        Q: list[np.ndarray] = []  # exact closest point per pair
        upper = np.full(n, np.inf)  # exact distance to some triangle: bound for pruning
        p_local = None if not len(finite) else o3d.core.Tensor((p[finite] - self._centre).astype(np.float32))

        def add(pts: np.ndarray, tri: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
            if q is None:
                q = self._exact(p[pts], tri)[0]
            P.append(pts), T.append(tri), Q.append(q)
            np.minimum.at(upper, pts, np.linalg.norm(p[pts] - q, axis=1))
            return q

        ring_todo = None
        if self._scene is not None and p_local is not None:
            g = self._scene.compute_closest_points(p_local)["primitive_ids"].numpy().astype(np.int64)
            ok = g < len(self._good)
            pts, g = finite[ok], g[ok]
            tri = self._good[g]
            q, region = self._exact(p[pts], tri)
            add(pts, tri, q)
            # neighbours only where a float32 near-tie is possible: closest point on or near an edge
            flag = region != 0
            inner = np.flatnonzero(~flag)
            flag[inner[self._edge_margin(q[inner], tri[inner]) < self.tie_margin]] = True
            ring_todo = (pts, g, flag, np.linalg.norm(p[pts] - q, axis=1))
        if len(self._sliver) and p_local is not None:
            # open3d's (approximate) nearest sliver, recomputed exactly: an upper bound, and the
            # answer beyond max_distance where the grid below does not reach
            s_id = self._sliver_scene().compute_closest_points(p_local)["primitive_ids"].numpy().astype(np.int64)
            ok = s_id < len(self._sliver)
            add(finite[ok], self._sliver[s_id[ok]])
        if ring_todo is not None:
            pts, g, flag, d_good = ring_todo
            fl = np.flatnonzero(flag & (d_good <= upper[pts] + self.tie_margin))
            if len(fl):
                gf = g[fl]
                owner, local = _ragged_arange(self._ring_ptr[gf + 1] - self._ring_ptr[gf])
                add(pts[fl][owner], self._ring_tri[self._ring_ptr[gf[owner]] + local])
        if len(self._sliver) and p_local is not None:
            # exact sliver candidates from the grid, pruned by the plane distance (a lower bound)
            keys, inside = self._grid.keys(p[finite])
            lo = np.searchsorted(self._sl_keys, keys, side="left")
            hi = np.searchsorted(self._sl_keys, keys, side="right")
            owner, local = _ragged_arange(np.where(inside, hi - lo, 0))
            sp, st = finite[owner], self._sl_tri[lo[owner] + local]
            plane = np.abs(_dot(p[sp] - self._A[st], self._normal[st]))
            keep = plane <= upper[sp] + TIE_TOLERANCE
            add(sp[keep], st[keep])
        dist = np.full(n, np.nan)
        dist[finite] = np.inf
        tri_out = np.full(n, -1, dtype=np.int64)
        closest = np.full((n, 3), np.nan)
        if not P or sum(len(x) for x in P) == 0:
            return dist, tri_out, closest
        pi, ti, q = np.concatenate(P), np.concatenate(T), np.concatenate(Q)
        off = p[pi] - q
        dabs = np.linalg.norm(off, axis=1)
        along = _dot(off, self._normal[ti])
        with np.errstate(invalid="ignore", divide="ignore"):
            align = np.where(dabs > 0, np.abs(along) / dabs, 1.0)
        # per point: minimal distance, ties broken by the best-aligned normal
        dmin = np.full(n, np.inf)
        np.minimum.at(dmin, pi, dabs)
        score = np.where(dabs <= dmin[pi] + TIE_TOLERANCE, -align, np.inf)
        order = np.lexsort((score, pi))
        first = order[np.r_[True, pi[order][1:] != pi[order][:-1]]]
        win = pi[first]
        dist[win] = np.where(along[first] < 0.0, -1.0, 1.0) * dabs[first]
        tri_out[win] = ti[first]
        closest[win] = q[first]
        return dist, tri_out, closest


# ------------------------------------------------------------------------------ evaluations


def mesh_distances(mesh: MeshDistance, xyz: np.ndarray, *, max_distance: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """Signed distances (k,) m of points (k, 3), NaN beyond max_distance (default: the mesh's) or
    for NaN input, and whether the nearest triangle is planar (k,) bool (None without a mask)."""
    max_distance = mesh.max_distance if max_distance is None else float(max_distance)
    res = mesh.query(xyz)
    d = np.where(np.abs(res.distance) <= max_distance, res.distance, np.nan)
    planar = None
    if mesh.planar is not None:
        planar = (res.triangle >= 0) & mesh.planar[np.maximum(res.triangle, 0)]
    return d, planar


def finish_mesh_evaluation(mesh: MeshDistance, distances: np.ndarray, planar: np.ndarray | None, n_points: int,
                           n_nan: int, max_distance: float) -> CloudEvaluation:  # fmt: skip
    """A :class:`CloudEvaluation` (method 'mesh') of collected distances; with a planar mask also
    ``extra['planar_stats']`` (stats of the points whose nearest triangle is planar)."""
    extra: dict[str, Any] = {"n_triangles": mesh.n_triangles, "n_slivers": mesh.n_slivers,
                             "n_degenerate": mesh.n_degenerate}  # fmt: skip
    if planar is not None:
        extra["planar_mask"] = planar
        extra["planar_stats"] = {k: v.to_dict() for k, v in
                                 distance_statistics(np.where(planar, distances, np.nan)).items()}  # fmt: skip
    return finish_evaluation("mesh", distances, n_points, n_nan, max_distance=max_distance,
                             n_planes=mesh.n_triangles, bounds=mesh.bounds, what="mesh", extra=extra)  # fmt: skip


def evaluate_mesh_distances(cloud: PointSource, mesh: MeshDistance, *, max_distance: float | None = None,
                            chunk: int = EVAL_CHUNK) -> CloudEvaluation:  # fmt: skip
    """Distances of cloud points to the true surface: statistics of the points within
    max_distance (default: the mesh's), plus, if the mesh labels planar triangles, of the points
    whose nearest triangle is planar (``extra['planar_stats']``, ``extra['planar_mask']``)."""
    max_distance = mesh.max_distance if max_distance is None else float(max_distance)
    parts, planar_parts = [], []
    n = n_nan = 0
    for xyz in iter_points(cloud, chunk):
        n += len(xyz)
        n_nan += int(np.count_nonzero(~np.all(np.isfinite(xyz), axis=1)))
        d, planar = mesh_distances(mesh, xyz, max_distance=max_distance)
        parts.append(d.astype(np.float32))
        if planar is not None:
            planar_parts.append(planar)
    dist = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    pmask = np.concatenate(planar_parts) if planar_parts else None
    return finish_mesh_evaluation(mesh, dist, pmask, n, n_nan, max_distance)


def sample_mesh_surface(vertices: np.ndarray, triangles: np.ndarray, density: float, *,
                        bounds: np.ndarray | None = None, seed: int = 0,
                        max_points: int = 50_000_000) -> np.ndarray:  # fmt: skip
    """Uniform random points (k, 3) m on the mesh surface, ``density`` points per m^2, kept only
    inside ``bounds`` (2, 3) if given (a TLS-like reference cloud for the paper's method).

    DataError if more than max_points would be generated inside the bounds.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    A, B, C = (V[F[:, k]] for k in range(3))
    if bounds is not None:
        lo = np.minimum(np.minimum(A, B), C)
        hi = np.maximum(np.maximum(A, B), C)
        keep = np.all((hi >= bounds[0]) & (lo <= bounds[1]), axis=1)
        A, B, C = A[keep], B[keep], C[keep]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    rng = np.random.default_rng(seed)
    expected = area * density
    counts = np.floor(expected + rng.random(len(area))).astype(np.int64)
    total = int(counts.sum())
    if total > max_points:
        raise DataError(f"sampling the mesh at {density:g} points/m^2 needs {total} points (> {max_points})")
    parts = []
    csum = np.cumsum(counts)
    start = 0
    budget = 4_000_000
    while start < len(counts):
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + budget, side="right")), start + 1)
        owner, _ = _ragged_arange(counts[start:stop])
        owner += start
        r1 = np.sqrt(rng.random(len(owner)))
        r2 = rng.random(len(owner))
        pts = (1 - r1)[:, None] * A[owner] + (r1 * (1 - r2))[:, None] * B[owner] + (r1 * r2)[:, None] * C[owner]
        if bounds is not None:
            pts = pts[np.all((pts >= bounds[0]) & (pts <= bounds[1]), axis=1)]
        parts.append(pts)
        start = stop
    return np.concatenate(parts) if parts else np.zeros((0, 3))
