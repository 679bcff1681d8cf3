"""Correspondences: feature planes of different segments and passes grouped into object planes.

1. Features are georeferenced with the current trajectory (eq. 2.6 at each feature's time).
2. Candidate pairs: centres within ``lidar.matching.radius`` (kd-tree, scipy cKDTree) whose
   normals agree within ``lidar.matching.max_angle_deg`` (normals point towards the scanner, so
   the two sides of a thin wall stay apart).  Pairs of one segment share the trajectory
   error and must agree within ``lidar.matching.local_distance`` (+3 sigma); pairs of different
   segments within ``lidar.matching.max_distance`` (the trajectory error between passes).
   A same-segment pair that is parallel but offset beyond the local gate is a *conflict*
   (two layers, e.g. road and the 12 cm higher sidewalk).
3. Local groups = connected components of the same-segment pairs.  Across segments, local
   groups are agglomerated closest first (rounds of mutual nearest neighbours by mean plane
   offset), never merging two clusters that hold a conflict: with a trajectory error below
   half the layer spacing, road and sidewalk never share an object plane although they are
   closer than ``lidar.matching.max_distance``.
4. Each group gets a weighted plane fit (centres weighted by 1/sigma_d^2, normals by
   1/sigma_tilt^2); groups whose members do not all fit their plane are repaired, all at
   once per pass: a few misfits are detached, otherwise the group is cut into spatial tiles
   (16 m, 8 m, ... down to twice the search radius) and the components recomputed inside
   each tile -- a slightly curved road becomes several object planes instead of one bent one.
5. Object planes seen from fewer than ``lidar.matching.min_segments`` segments are dropped.

Each object plane carries its initial centre and normal ``(c0, n0)`` and orthonormal in-plane
axes ``(k1_0, k2_0)``; the adjustment estimates ``(d, alpha, beta)`` relative to them (MATH.md
"Planes").  :func:`reject_outliers` drops correspondences with large whitened residuals
between iterations; re-association is simply :func:`associate` with the updated trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from kls_fusion.errors import DataError
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.features import PlaneFeatures
from kls_fusion.lidar.georeference import ScannerMount, georeference_vectors

if TYPE_CHECKING:
    from kls_fusion.config import LidarConfig

_TILE_START = 16.0  # m, first tile size when splitting a group that does not fit one plane
_DETACH_FRACTION = 0.2  # groups with at most this fraction of misfits just lose them
_MAX_MERGE_ROUNDS = 500


@dataclass(frozen=True, eq=False)
class ObjectPlanes:
    """Object planes in the map frame (initial values of the adjustment's plane parameters).

    c0, n0: (P, 3) centre and unit normal; k1, k2: (P, 3) orthonormal in-plane axes
    (k1 x k2 = n0); n_features, n_segments: (P,) int64.
    """

    c0: np.ndarray
    n0: np.ndarray
    k1: np.ndarray
    k2: np.ndarray
    n_features: np.ndarray
    n_segments: np.ndarray

    def __len__(self) -> int:
        return int(self.c0.shape[0])

    def select(self, index: np.ndarray) -> ObjectPlanes:
        """Planes ``index`` (bool mask or integer array)."""
        return ObjectPlanes(*(getattr(self, f)[index] for f in ("c0", "n0", "k1", "k2", "n_features", "n_segments")))


@dataclass(frozen=True, eq=False)
class PlaneAssociation:
    """Correspondences feature -> object plane.

    planes: the object planes; feature: (K,) int64 index into the PlaneFeatures;
    plane: (K,) int64 index into ``planes`` (rows sorted by plane).
    """

    planes: ObjectPlanes
    feature: np.ndarray
    plane: np.ndarray

    def __len__(self) -> int:
        return int(self.feature.shape[0])


def in_plane_axes(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic orthonormal (k1, k2), each (P, 3), with k1 x k2 = n for unit normals (P, 3)."""
    n = np.asarray(n, dtype=float)
    a = np.where((np.abs(n[:, 0]) < 0.9)[:, None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    k1 = a - np.einsum("ij,ij->i", a, n)[:, None] * n
    k1 /= np.linalg.norm(k1, axis=1, keepdims=True)
    k2 = np.cross(n, k1)
    return k1, k2


def georeference_features(
    features: PlaneFeatures, trajectory: PoseInterpolator, mount: ScannerMount
) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame centres (m, 3) and unit normals (m, 3) of features at their own times."""
    if len(features) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return georeference_vectors(features.t_ns, features.c_scanner, features.n_scanner, trajectory, mount)


def feature_weights(features: PlaneFeatures) -> tuple[np.ndarray, np.ndarray]:
    """(w_d, w_n): 1/sigma_d^2 (1/m^2) and 1/mean tilt variance (1/rad^2) per feature."""
    w_d = 1.0 / np.maximum(features.sigma_d**2, 1e-12)
    w_n = 1.0 / np.maximum(np.mean(features.sigma_tilt**2, axis=1), 1e-12)
    return w_d, w_n


def fit_planes(
    c: np.ndarray, n: np.ndarray, w_d: np.ndarray, w_n: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted plane per group, batched: centre (G, 3) and unit normal (G, 3).

    Minimises sum w_d ((c_i - c0) . n)^2 + sum w_n |n_i x n|^2: c0 is the w_d-weighted mean
    and n the eigenvector of the smallest eigenvalue of
    ``sum w_d (c_i - c0)(c_i - c0)^T + sum w_n (I - n_i n_i^T)``, signed like sum w_n n_i.
    """
    W = np.bincount(group, weights=w_d, minlength=n_groups)
    c0 = (np.stack([np.bincount(group, weights=w_d * c[:, j], minlength=n_groups) for j in range(3)], 1)
          / np.maximum(W, 1e-300)[:, None])
    dc = c - c0[group]
    S = np.zeros((n_groups, 3, 3))
    nsum = np.stack([np.bincount(group, weights=w_n * n[:, j], minlength=n_groups) for j in range(3)], 1)
    Wn = np.bincount(group, weights=w_n, minlength=n_groups)
    for i in range(3):
        for j in range(i, 3):
            v = np.bincount(group, weights=w_d * dc[:, i] * dc[:, j] - w_n * n[:, i] * n[:, j], minlength=n_groups)
            if i == j:
                v = v + Wn
            S[:, i, j] = v
            S[:, j, i] = v
    _, vec = np.linalg.eigh(S)
    n0 = vec[:, :, 0]
    n0 *= np.where(np.einsum("ij,ij->i", n0, nsum) < 0.0, -1.0, 1.0)[:, None]
    return c0, n0


def _components(n_nodes: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    g = coo_matrix((np.ones(i.shape[0], np.int8), (i, j)), shape=(n_nodes, n_nodes))
    _, lab = connected_components(g, directed=False)
    out: np.ndarray = lab.astype(np.int64)
    return out


def _misfit(c: np.ndarray, n: np.ndarray, c0: np.ndarray, n0: np.ndarray, cos_max: float, d_max: float) -> np.ndarray:
    ang_ok = np.einsum("ij,ij->i", n, n0) >= cos_max
    dist_ok = np.abs(np.einsum("ij,ij->i", c - c0, n0)) <= d_max
    out: np.ndarray = ~(ang_ok & dist_ok)
    return out


def group_features(
    c_map: np.ndarray,
    n_map: np.ndarray,
    w_d: np.ndarray,
    w_n: np.ndarray,
    segment: np.ndarray,
    cfg: LidarConfig,
) -> np.ndarray:
    """(m,) int64 group label per feature (labels 0..G-1; singletons get their own label).

    Pairs inside one segment must agree within ``lidar.matching.local_distance`` (+3 sigma),
    pairs across segments within ``lidar.matching.max_distance`` (the trajectory error between
    passes); see the module docstring.
    """
    m = c_map.shape[0]
    if m == 0:
        return np.zeros(0, np.int64)
    radius = cfg.matching.radius if cfg.matching.radius > 0 else 1.5 * cfg.features.voxel
    cos_max = float(np.cos(np.deg2rad(cfg.matching.max_angle_deg)))
    d_max = float(cfg.matching.max_distance)
    pairs = cKDTree(c_map).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    dc = c_map[j] - c_map[i]
    off = 0.5 * np.abs(np.einsum("ij,ij->i", dc, n_map[i] + n_map[j]))
    gap = np.maximum(np.abs(np.einsum("ij,ij->i", dc, n_map[i])), np.abs(np.einsum("ij,ij->i", dc, n_map[j])))
    same_seg = segment[i] == segment[j]
    sig = np.sqrt(1.0 / w_d[i] + 1.0 / w_d[j])
    ok = (np.einsum("ij,ij->i", n_map[i], n_map[j]) >= cos_max) & (gap <= d_max)
    tight = gap <= cfg.matching.local_distance + 3.0 * sig
    conflict = ok & same_seg & ~tight  # one segment, parallel, but offset: two layers
    ok &= ~same_seg | tight
    ci_conf, cj_conf = i[conflict], j[conflict]
    i, j, off, same_seg = i[ok], j[ok], off[ok], same_seg[ok]
    # local groups: one segment's features of one surface (they share the trajectory error)
    loc = _components(m, i[same_seg], j[same_seg])
    L = int(loc.max()) + 1
    lab_loc = _merge_local_groups(
        L, loc[i[~same_seg]], loc[j[~same_seg]], off[~same_seg], loc[ci_conf], loc[cj_conf]
    )
    lab = lab_loc[loc]
    tile = _TILE_START
    while True:
        G = int(lab.max()) + 1
        c0, n0 = fit_planes(c_map, n_map, w_d, w_n, lab, G)
        bad = _misfit(c_map, n_map, c0[lab], n0[lab], cos_max, d_max)
        n_bad = np.bincount(lab, weights=bad, minlength=G)
        size = np.bincount(lab, minlength=G)
        if not n_bad.any():
            break
        final = tile < 2.0 * radius
        detach_grp = (n_bad > 0) & ((n_bad <= _DETACH_FRACTION * size) | final)
        split_grp = (n_bad > 0) & ~detach_grp
        new_lab = lab.copy()
        # detached misfits: singletons
        det = bad & detach_grp[lab]
        new_lab[det] = G + np.arange(int(det.sum()))
        # split groups: cut into tiles, components inside each tile
        sp = split_grp[lab]
        if sp.any():
            cell = np.floor(c_map[sp] / tile).astype(np.int64)
            _, tile_id = np.unique(np.column_stack([lab[sp], cell]), axis=0, return_inverse=True)
            new_lab[sp] = G + int(det.sum()) + tile_id.ravel()
        same = new_lab[i] == new_lab[j]
        lab = _components(m, i[same], j[same])
        if final:
            break
        tile *= 0.5
    # one last fit: any member that still does not fit its plane becomes a singleton
    G = int(lab.max()) + 1
    c0, n0 = fit_planes(c_map, n_map, w_d, w_n, lab, G)
    bad = _misfit(c_map, n_map, c0[lab], n0[lab], cos_max, d_max)
    if bad.any():
        lab = lab.copy()
        lab[bad] = G + np.arange(int(bad.sum()))
    _, lab = np.unique(lab, return_inverse=True)
    return lab.astype(np.int64)


def _merge_local_groups(
    L: int, a: np.ndarray, b: np.ndarray, off: np.ndarray, conf_a: np.ndarray, conf_b: np.ndarray
) -> np.ndarray:
    """Agglomerate local groups across segments, closest first, never joining a conflict.

    a, b: (e,) local groups of the two features of each cross-segment pair, off: (e,) their
    plane offset (m); conf_a, conf_b: local groups that must stay apart (two parallel layers
    of one segment).  In each round every cluster picks the cluster with the smallest mean
    offset among the allowed ones, and mutual picks merge (the globally closest pair always
    is one, so each round makes progress); all clusters of a round are handled at once.
    Returns (L,) int64 cluster label per local group.
    """
    cl = np.arange(L, dtype=np.int64)
    conf_a, conf_b = conf_a[conf_a != conf_b], conf_b[conf_a != conf_b]
    for _ in range(_MAX_MERGE_ROUNDS):
        A, B = cl[a], cl[b]
        keep = A != B
        if not keep.any():
            break
        lo, hi = np.minimum(A[keep], B[keep]), np.maximum(A[keep], B[keep])
        code = lo * L + hi
        uc, inv = np.unique(code, return_inverse=True)
        mean_off = np.bincount(inv, weights=off[keep]) / np.bincount(inv)
        if conf_a.size:
            ca, cb = cl[conf_a], cl[conf_b]
            forbidden = np.minimum(ca, cb) * L + np.maximum(ca, cb)
            allowed = ~np.isin(uc, forbidden)
            uc, mean_off = uc[allowed], mean_off[allowed]
        if uc.size == 0:
            break
        X, Y = uc // L, uc % L
        # best partner of each cluster: sort candidate (cluster, offset) rows, take the first
        cand_c = np.concatenate([X, Y])
        cand_p = np.concatenate([Y, X])
        cand_o = np.concatenate([mean_off, mean_off])
        order = np.lexsort((cand_p, cand_o, cand_c))
        first = np.concatenate([[True], cand_c[order][1:] != cand_c[order][:-1]])
        best_of = np.full(L, -1, np.int64)
        best_of[cand_c[order][first]] = cand_p[order][first]
        mutual = (best_of[X] == Y) & (best_of[Y] == X)
        mx, my = X[mutual], Y[mutual]
        relabel = np.arange(L, dtype=np.int64)
        relabel[my] = mx
        cl = relabel[cl]
    _, cl = np.unique(cl, return_inverse=True)
    return cl.astype(np.int64)


def associate(
    features: PlaneFeatures,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
    cfg: LidarConfig,
) -> PlaneAssociation:
    """Group features into object planes with the current trajectory (see the module docstring).

    Returns the association of every feature that belongs to a kept object plane.
    """
    c_map, n_map = georeference_features(features, trajectory, mount)
    w_d, w_n = feature_weights(features)
    lab = group_features(c_map, n_map, w_d, w_n, features.segment, cfg)
    return _build(features, c_map, n_map, w_d, w_n, lab, int(cfg.matching.min_segments))


def _build(
    features: PlaneFeatures,
    c_map: np.ndarray,
    n_map: np.ndarray,
    w_d: np.ndarray,
    w_n: np.ndarray,
    lab: np.ndarray,
    min_segments: int,
) -> PlaneAssociation:
    m = lab.shape[0]
    if m == 0:
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, np.int64)
        return PlaneAssociation(ObjectPlanes(z3, z3, z3, z3, zi, zi), zi, zi.copy())
    G = int(lab.max()) + 1
    seg_pairs = np.unique(np.column_stack([lab, features.segment]), axis=0)
    n_seg = np.bincount(seg_pairs[:, 0], minlength=G)
    n_feat = np.bincount(lab, minlength=G)
    keep_grp = (n_seg >= max(min_segments, 1)) & (n_feat >= 2)
    new_index = np.full(G, -1, np.int64)
    new_index[keep_grp] = np.arange(int(keep_grp.sum()))
    rows = np.flatnonzero(keep_grp[lab])
    plane = new_index[lab[rows]]
    order = np.argsort(plane, kind="stable")
    rows, plane = rows[order], plane[order]
    P = int(keep_grp.sum())
    c0, n0 = fit_planes(c_map[rows], n_map[rows], w_d[rows], w_n[rows], plane, P)
    k1, k2 = in_plane_axes(n0) if P else (np.zeros((0, 3)), np.zeros((0, 3)))
    planes = ObjectPlanes(c0, n0, k1, k2, n_feat[keep_grp].astype(np.int64), n_seg[keep_grp].astype(np.int64))
    return PlaneAssociation(planes, rows.astype(np.int64), plane.astype(np.int64))


def reject_outliers(
    assoc: PlaneAssociation,
    features: PlaneFeatures,
    residuals_whitened: np.ndarray,
    *,
    k_sigma: float,
    min_segments: int = 2,
) -> tuple[PlaneAssociation, np.ndarray, np.ndarray]:
    """Drop correspondences whose whitened residual norm exceeds ``k_sigma``, then planes left
    with fewer than ``min_segments`` segments (or fewer than 2 features).

    Args:
        assoc: the current association (K rows).
        features: the features it indexes.
        residuals_whitened: (K, 3) whitened residuals (r_d, r_1, r_2) of its rows.
        k_sigma: threshold on |r| (a 3-vector of unit-variance components; e.g.
            ``lidar.adjustment.reject_sigma``).

    Returns:
        (association, plane_map, kept): the reduced association, its planes keeping their initial
        (c0, n0, k1, k2); (P_old,) int64 new plane index of each old plane (-1 = dropped)
        so that the estimator can carry its plane parameters over; (K,) bool, the rows kept (the
        reduced association's rows are these, in order).
    """
    r = np.asarray(residuals_whitened, dtype=float)
    if r.shape != (len(assoc), 3):
        raise DataError(f"reject_outliers: residuals have shape {r.shape}, expected ({len(assoc)}, 3)")
    keep = np.sqrt(np.sum(r * r, axis=1)) <= k_sigma
    P = len(assoc.planes)
    feat, plane = assoc.feature[keep], assoc.plane[keep]
    if feat.size:
        seg_pairs = np.unique(np.column_stack([plane, features.segment[feat]]), axis=0)
        n_seg = np.bincount(seg_pairs[:, 0], minlength=P)
    else:
        n_seg = np.zeros(P, np.int64)
    n_feat = np.bincount(plane, minlength=P)
    keep_plane = (n_seg >= max(min_segments, 1)) & (n_feat >= 2)
    plane_map = np.full(P, -1, np.int64)
    plane_map[keep_plane] = np.arange(int(keep_plane.sum()))
    rows = keep_plane[plane]
    kept = keep & keep_plane[assoc.plane]
    planes = assoc.planes.select(keep_plane)
    planes = ObjectPlanes(planes.c0, planes.n0, planes.k1, planes.k2, n_feat[keep_plane].astype(np.int64),
                          n_seg[keep_plane].astype(np.int64))
    return PlaneAssociation(planes, feat[rows], plane_map[plane[rows]]), plane_map, kept
