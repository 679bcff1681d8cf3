"""Plane features of one segment: robust, adaptive plane detection on an octree of cells.

Method (in the spirit of Nurunnabi et al. 2015, robust PCA with adaptive neighbourhoods),
run on the segment's points georeferenced with the current trajectory:

1. Cells of ``lidar.features.voxel`` (1 m) are formed by sorting point keys; cells with fewer
   than ``feature_min_points`` points are dropped.
2. Hypotheses per cell, deterministic: the PCA plane of the whole cell and the PCA planes of
   its eight octants (octants that are a sheet: >= 5 points, l2 >= 4 l3, l2/l1 not
   degenerate).  Each is scored with a truncated quadratic (MSAC) over the cell's points,
   with a band of 3x the median octant thickness (capped at 3 x feature_max_thickness); the
   best seeds the fit.  Octant hypotheses make the start independent of the cell's mixture:
   in a cell with road, curb face and sidewalk a pure road or sidewalk octant wins, and a
   tilted compromise through two parallel strips loses against either strip.
3. Robust refit (all cells at once), three times: distances to the current plane -> robust
   scale ``sigma = 1.4826 median|d|`` over the points within twice the current band ->
   inliers ``|d| <= feature_inlier_sigma * sigma`` -> PCA of the inliers.  l3 is then
   corrected for the truncation of the inlier band (variance of a truncated normal) so that
   it estimates the noise normal to the plane.
4. Acceptance: enough inliers, robust thickness ``sigma <= feature_max_thickness``, a 2-D
   extent (``l2/l1 >= feature_min_ratio`` and ``sqrt(12 l2) >= feature_min_extent * cell``),
   a *contrast* ``inliers / points within 3x the band >= feature_min_contrast`` (a noisy
   volume such as a tree has about 1/3), an incidence angle below
   ``feature_max_incidence_deg`` (also removes the pseudo-plane of a single scan line, which
   contains its rays) and a *solidity* ``fraction of inliers whose acquisition-order
   neighbour is an inlier of the same plane >= feature_min_solidity`` (a see-through fence
   or foliage breaks every scan line into isolated hits; a solid surface gives runs).
5. The inliers of accepted planes are removed; the other points of an accepted cell get a
   second round at the same size (a second surface in the cell), and the points of rejected
   cells go down to cells of half the size, to ``feature_min_voxel`` (0.25 m).  Large planes
   are found as 1 m patches, small ones (a 12 cm curb face, a 0.6 m chimney side) in the
   finer cells once the larger surfaces around them are explained.

Everything is batched over the cells of a round (sort by key, ``np.add.reduceat`` moments,
batched ``eigh``); the only Python loops are over levels, rounds, refit iterations and the
nine hypothesis slots.

Each feature is reported in the SCANNER frame at its time t (mean inlier time): the
map-frame centroid and normal are transformed back with the pose at t, so eq. 2.6 at t
reproduces them.  Its covariance parameters follow MATH.md "Planes".
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import erf

from kls_fusion.errors import DataError
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.georeference import ScannerMount, georeference, vectors_to_scanner
from kls_fusion.lidar.mount_sensitivity import mount_sensitivity
from kls_fusion.types import Container, Scan

if TYPE_CHECKING:
    from kls_fusion.config import LidarConfig

_BITS = 19  # per axis in the cell key: 2^19 cells of the finest size per axis
_MAX_INCIDENCE_TAN = float(np.tan(np.deg2rad(85.0)))
_SIGMA_FLOOR = 1e-4  # m, robust scale floor (exact synthetic planes)
_REFIT_ITERATIONS = 3
_ROUNDS_PER_LEVEL = 2


@dataclass(frozen=True, eq=False)
class PlaneFeatures(Container):
    """Plane features in the scanner frame at their own times (input of the plane constraints).

    t_ns: (m,) int64 mean acquisition time of the feature's points;
    c_scanner: (m, 3) centroid, m, scanner frame at t; n_scanner: (m, 3) unit normal, scanner
    frame, pointing towards the scanner origin; e1_scanner, e2_scanner: (m, 3) in-plane
    principal axes (largest, second eigenvalue); eigenvalues: (m, 3) l1 >= l2 >= l3 of the
    points' covariance, m^2; n_points: (m,) int64; sigma_fp: (m,) footprint sigma along the
    normal, m; segment: (m,) int64 segment index; cell_size: (m,) m; thickness: (m,) robust
    sigma of the normal distances, m.

    mount_sensitivity: (m, 6, 9) first-order change of the centre (rows 0-2) and normal (rows
    3-5), imu frame at t, beyond the rigid scanner-frame model, with the lever arm, the
    boresight (right perturbation) and the trajectory's velocity (map frame)
    (:mod:`kls_fusion.lidar.mount_sensitivity`); M_extraction (m, 3, 3) and l_extraction (m, 3):
    the mount the feature was extracted with; R_extraction (m, 3, 3) and v_extraction (m, 3):
    R_map_imu and the velocity at t on the trajectory it was extracted with (the plane
    constraints' sensitivity terms act on the trajectory's departure from them: a velocity
    change or a rotation shears the swept patch).  Defaults: zero sensitivity (the rigid model), the identity mount and
    rotation, zero velocity; a sensitivity without its extraction trajectory is refused
    (features saved before those fields existed: re-run the features step).
    """

    t_ns: np.ndarray
    c_scanner: np.ndarray
    n_scanner: np.ndarray
    e1_scanner: np.ndarray
    e2_scanner: np.ndarray
    eigenvalues: np.ndarray
    n_points: np.ndarray
    sigma_fp: np.ndarray
    segment: np.ndarray
    cell_size: np.ndarray
    thickness: np.ndarray
    mount_sensitivity: np.ndarray | None = None
    M_extraction: np.ndarray | None = None
    l_extraction: np.ndarray | None = None
    R_extraction: np.ndarray | None = None
    v_extraction: np.ndarray | None = None

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Unpickling (``--resume``) a result saved before the mount fields existed: the defaults."""
        self.__dict__.update(state)
        for name in ("mount_sensitivity", "M_extraction", "l_extraction", "R_extraction", "v_extraction"):
            self.__dict__.setdefault(name, None)
        self.__post_init__()

    def __post_init__(self) -> None:
        m = int(self.t_ns.shape[0])
        if ((self.R_extraction is None or self.v_extraction is None) and self.mount_sensitivity is not None
                and np.any(self.mount_sensitivity)):
            raise DataError("plane features carry a mount sensitivity but not the trajectory rotation they were "
                            "extracted with (saved by an older kls_fusion?): run the features step again")
        defaults: tuple[tuple[str, Callable[[], np.ndarray]], ...] = (
            ("mount_sensitivity", lambda: np.zeros((m, 6, 9))),
            ("M_extraction", lambda: np.broadcast_to(np.eye(3), (m, 3, 3)).copy()),
            ("l_extraction", lambda: np.zeros((m, 3))),
            ("R_extraction", lambda: np.broadcast_to(np.eye(3), (m, 3, 3)).copy()),
            ("v_extraction", lambda: np.zeros((m, 3))))
        for name, default in defaults:
            if getattr(self, name) is None:
                object.__setattr__(self, name, default())
        self._check(
            c_scanner=(3,), n_scanner=(3,), e1_scanner=(3,), e2_scanner=(3,), eigenvalues=(3,),
            n_points=(), sigma_fp=(), segment=(), cell_size=(), thickness=(),
            mount_sensitivity=(6, 9), M_extraction=(3, 3), l_extraction=(3,), R_extraction=(3, 3),
            v_extraction=(3,),
        )

    @classmethod
    def empty(cls) -> PlaneFeatures:
        """No features."""
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, np.int64)
        z = np.zeros(0)
        return cls(zi, z3, z3, z3, z3, z3, zi, z, zi, z, z)

    @property
    def sigma_d(self) -> np.ndarray:
        """(m,) sigma of the offset residual r_d: sqrt(l3/N + sigma_fp^2), m."""
        out: np.ndarray = np.sqrt(self.eigenvalues[:, 2] / self.n_points + self.sigma_fp**2)
        return out

    @property
    def sigma_tilt(self) -> np.ndarray:
        """(m, 2) sigma of the normal's tilt towards e1 and e2: sqrt(l3/(N l1)), sqrt(l3/(N l2)), rad."""
        l3n = self.eigenvalues[:, 2:3] / self.n_points[:, None]
        out: np.ndarray = np.sqrt(l3n / self.eigenvalues[:, :2])
        return out

    def normal_covariance_scanner(self) -> np.ndarray:
        """(m, 3, 3) covariance of n_scanner: l3/N (e1 e1^T / l1 + e2 e2^T / l2), scanner frame."""
        v = self.sigma_tilt**2
        e1, e2 = self.e1_scanner, self.e2_scanner
        out: np.ndarray = v[:, 0, None, None] * e1[:, :, None] * e1[:, None, :] + v[:, 1, None, None] * e2[:, :, None] * e2[:, None, :]
        return out


@dataclass(frozen=True, eq=False)
class MapPlanes:
    """Planes detected in map-frame points (intermediate of :func:`extract_features`).

    centre, normal, e1, e2: (m, 3) map frame (normal sign arbitrary); eigenvalues (m, 3)
    descending, m^2; n_points (m,); t_ns (m,) int64 mean inlier time; cell_size (m,);
    thickness (m,) robust sigma; labels (n,) int64 plane index of every input point or -1.
    """

    centre: np.ndarray
    normal: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    eigenvalues: np.ndarray
    n_points: np.ndarray
    t_ns: np.ndarray
    cell_size: np.ndarray
    thickness: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return int(self.centre.shape[0])


# --------------------------------------------------------------------------- batched helpers


def _group_moments(xl: np.ndarray, w: np.ndarray | None, starts: np.ndarray):  # type: ignore[no-untyped-def]
    """Weight sum (g,), mean (g, 3) and covariance (g, 3, 3) of contiguous groups."""
    if w is None:
        W = np.diff(np.append(starts, xl.shape[0])).astype(float)
        xw = xl
    else:
        W = np.add.reduceat(w, starts)
        xw = xl * w[:, None]
    S1 = np.add.reduceat(xw, starts, axis=0)
    prod = np.empty((xl.shape[0], 6))
    prod[:, 0] = xw[:, 0] * xl[:, 0]
    prod[:, 1] = xw[:, 0] * xl[:, 1]
    prod[:, 2] = xw[:, 0] * xl[:, 2]
    prod[:, 3] = xw[:, 1] * xl[:, 1]
    prod[:, 4] = xw[:, 1] * xl[:, 2]
    prod[:, 5] = xw[:, 2] * xl[:, 2]
    S2 = np.add.reduceat(prod, starts, axis=0)
    Wd = np.maximum(W, 1e-300)[:, None]
    mean = S1 / Wd
    m2 = S2 / Wd
    cov = np.empty((starts.shape[0], 3, 3))
    ij = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    for c, (i, j) in enumerate(ij):
        v = m2[:, c] - mean[:, i] * mean[:, j]
        cov[:, i, j] = v
        cov[:, j, i] = v
    return W, mean, cov


def _grouped_median(values: np.ndarray, mask: np.ndarray, group: np.ndarray, n_groups: int, vmax: float) -> np.ndarray:
    """Median of non-negative ``values[mask]`` per group (groups sorted, 0..n_groups-1); NaN if empty."""
    v = values[mask]
    g = group[mask]
    key = g + np.minimum(v * (1.0 / vmax), 0.9999999)
    vs = v[np.argsort(key)]
    cnt = np.bincount(g, minlength=n_groups)
    start = np.cumsum(cnt) - cnt
    lo = np.clip(start + (cnt - 1) // 2, 0, max(vs.shape[0] - 1, 0))
    hi = np.clip(start + cnt // 2, 0, max(vs.shape[0] - 1, 0))
    if vs.shape[0] == 0:
        return np.full(n_groups, np.nan)
    return np.where(cnt > 0, 0.5 * (vs[lo] + vs[hi]), np.nan)


def _row_nanmedian(a: np.ndarray, empty: float) -> np.ndarray:
    """Median of the finite entries of each row of (g, k) ``a`` (``np.nanmedian(axis=1)`` by one sort:
    NaN sorts last); ``empty`` for rows without any."""
    s = np.sort(a, axis=1)
    k = np.isfinite(a).sum(axis=1)
    r = np.arange(a.shape[0])
    lo = np.maximum((k - 1) // 2, 0)
    hi = np.maximum(k // 2, 0)
    out: np.ndarray = np.where(k > 0, 0.5 * (s[r, lo] + s[r, np.minimum(hi, a.shape[1] - 1)]), empty)
    return out


def _dist(xl: np.ndarray, centre: np.ndarray, normal: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Signed distances of cell-local points to per-cell planes (broadcast by repeat)."""
    off = np.einsum("ij,ij->i", centre, normal)
    nr = np.repeat(normal, counts, axis=0)
    out: np.ndarray = np.einsum("ij,ij->i", xl, nr) - np.repeat(off, counts)
    return out


# --------------------------------------------------------------------------- detection


def detect_planes(
    xyz_map: np.ndarray,
    t_ns: np.ndarray,
    cfg: LidarConfig,
    *,
    viewpoint: Callable[[np.ndarray], np.ndarray] | None = None,
) -> MapPlanes:
    """Plane patches in (n, 3) map-frame points with (n,) int64 acquisition times.

    See the module docstring for the method.  Points are processed in acquisition order
    (sorted by time here) so that the solidity test sees scan-line neighbours.
    ``viewpoint(t_ns) -> (m, 3)`` gives the scanner origin in map at times; with it,
    candidate planes seen at an incidence above ``lidar.features.max_incidence_deg`` are
    rejected -- this also removes the pseudo-planes a single scan line forms (its points lie
    in the scanning plane, which contains the rays).
    """
    X_in = np.asarray(xyz_map, dtype=float)
    t_in = np.asarray(t_ns, dtype=np.int64)
    n = X_in.shape[0]
    if X_in.ndim != 2 or X_in.shape[1] != 3 or t_in.shape != (n,):
        raise DataError(f"detect_planes: expected (n, 3) points and (n,) times, got {X_in.shape}, {t_in.shape}")
    if n and not np.all(np.isfinite(X_in)):
        raise DataError("detect_planes: non-finite point coordinates")
    if n and bool(np.all(t_in[1:] >= t_in[:-1])):  # already in time order (a segment): no gather
        perm = np.arange(n)
        X, t = np.ascontiguousarray(X_in), t_in
    else:
        perm = np.argsort(t_in, kind="stable")
        X = X_in[perm]
        t = t_in[perm]
    t_ref = int(t[0]) if n else 0
    tf = (t - t_ref).astype(float)
    labels = np.full(n, -1, np.int64)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("c", "n", "e1", "e2", "ev", "np", "t", "cell", "thick")}
    if n < cfg.features.min_points:
        return _assemble(out, labels, perm, t_ref)

    origin = X.min(axis=0) - 1e-6
    levels: list[float] = []
    v = float(cfg.features.voxel)
    while v >= cfg.features.min_voxel * (1.0 - 1e-9) or not levels:
        levels.append(v)
        v *= 0.5
    span = (X.max(axis=0) - origin).max()
    if span / (levels[-1] * 0.5) >= 2 ** (_BITS + 1):
        raise DataError(f"detect_planes: segment spans {span:.0f} m, too large for {levels[-1]} m cells")

    n_found = 0
    active = np.arange(n)
    for v in levels:
        carry = []  # points that go down to the next level
        for _rnd in range(_ROUNDS_PER_LEVEL):
            if active.shape[0] < cfg.features.min_points:
                break
            res = _round(X, tf, active, v, origin, cfg, labels, n_found, t_ref, viewpoint)
            n_acc = res["centre"].shape[0]
            if n_acc:
                out["c"].append(res["centre"])
                out["n"].append(res["normal"])
                out["e1"].append(res["e1"])
                out["e2"].append(res["e2"])
                out["ev"].append(res["eigenvalues"])
                out["np"].append(res["n_points"])
                out["t"].append(res["t_mean"])
                out["cell"].append(np.full(n_acc, v))
                out["thick"].append(res["thickness"])
                n_found += n_acc
            carry.append(res["rejected"])
            active = res["leftover"]  # the rest of accepted cells: one more round at this size
        carry.append(active)
        active = np.sort(np.concatenate(carry)) if carry else active
    return _assemble(out, labels, perm, t_ref)


def _assemble(out: dict[str, list[np.ndarray]], labels: np.ndarray, perm: np.ndarray, t_ref: int) -> MapPlanes:
    def cat(key: str, shape: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(out[key]) if out[key] else np.zeros((0, *shape))

    lab = np.empty_like(labels)
    lab[perm] = labels
    t_mean = cat("t", ())
    return MapPlanes(
        centre=cat("c", (3,)),
        normal=cat("n", (3,)),
        e1=cat("e1", (3,)),
        e2=cat("e2", (3,)),
        eigenvalues=cat("ev", (3,)),
        n_points=cat("np", ()).astype(np.int64),
        t_ns=t_ref + np.round(t_mean).astype(np.int64),  # int64 sum: no float rounding near 1.7e18
        cell_size=cat("cell", ()),
        thickness=cat("thick", ()),
        labels=lab,
    )


def _round(
    X: np.ndarray,
    tf: np.ndarray,
    active: np.ndarray,
    v: float,
    origin: np.ndarray,
    cfg: LidarConfig,
    labels: np.ndarray,
    label0: int,
    t_ref: int,
    viewpoint: Callable[[np.ndarray], np.ndarray] | None,
) -> dict[str, np.ndarray]:
    """One round at cell size v over the points ``active`` (indices into X, time order)."""
    min_pts = int(cfg.features.min_points)
    x = X[active]
    q = np.floor((x - origin) * (2.0 / v)).astype(np.int64)  # octant-resolution integer coords
    ijk = q >> 1
    key = (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]
    key8 = (key << 3) | ((q[:, 0] & 1) | ((q[:, 1] & 1) << 1) | ((q[:, 2] & 1) << 2))
    order = np.argsort(key8, kind="stable")
    k8 = key8[order]
    gidx = active[order]
    parent = k8 >> 3
    brk = np.flatnonzero(parent[1:] != parent[:-1]) + 1
    cstart = np.concatenate([[0], brk])
    ccount = np.diff(np.append(cstart, k8.shape[0]))
    big = ccount >= min_pts
    empty: dict[str, np.ndarray] = {
        "centre": np.zeros((0, 3)), "rejected": np.zeros(0, np.int64), "leftover": np.zeros(0, np.int64),
    }
    if not big.any():
        return empty
    keep = np.repeat(big, ccount)
    k8 = k8[keep]
    gidx = gidx[keep]
    parent = parent[keep]
    ccount = ccount[big]
    nc = ccount.shape[0]
    cstart = np.cumsum(ccount) - ccount
    cid = np.repeat(np.arange(nc), ccount)
    pk = parent[cstart]
    mask = (1 << _BITS) - 1
    cijk = np.stack([(pk >> (2 * _BITS)) & mask, (pk >> _BITS) & mask, pk & mask], axis=1)
    ccentre = origin + (cijk + 0.5) * v
    xl = X[gidx] - np.repeat(ccentre, ccount, axis=0)
    npts = xl.shape[0]

    # ---- hypotheses: the cell's PCA plane and its octants' PCA planes
    H_c = np.zeros((nc, 9, 3))
    H_n = np.zeros((nc, 9, 3))
    H_ok = np.zeros((nc, 9), dtype=bool)
    _, mean, cov = _group_moments(xl, None, cstart)
    ev, evec = np.linalg.eigh(cov)
    H_c[:, 0] = mean
    H_n[:, 0] = evec[:, :, 0]
    H_ok[:, 0] = True
    chbrk = np.flatnonzero(k8[1:] != k8[:-1]) + 1
    chstart = np.concatenate([[0], chbrk])
    chcount = np.diff(np.append(chstart, npts))
    _, chmean, chcov = _group_moments(xl, None, chstart)
    chev, chvec = np.linalg.eigh(chcov)
    ch_ok = (
        (chcount >= 5)
        & (chev[:, 1] >= 4.0 * np.maximum(chev[:, 0], 0.0))
        & (chev[:, 1] >= cfg.features.min_ratio * chev[:, 2])
        & (chev[:, 1] > 0.0)
    )
    ch_cell = cid[chstart]
    ch_slot = 1 + (k8[chstart] & 7)
    H_c[ch_cell, ch_slot] = chmean
    H_n[ch_cell, ch_slot] = chvec[:, :, 0]
    H_ok[ch_cell, ch_slot] = ch_ok

    # scoring band per cell from the thickness of its sheet-like octants (a mixture of two
    # parallel strips then loses against either pure strip), capped by 3 x max thickness
    tau = 3.0 * float(cfg.features.max_thickness)
    oct_thick = np.full((nc, 8), np.nan)
    oct_thick[ch_cell[ch_ok], ch_slot[ch_ok] - 1] = np.sqrt(np.maximum(chev[ch_ok, 0], 0.0))
    med_thick = _row_nanmedian(oct_thick, tau / 3.0)
    tau_cell = np.clip(3.0 * med_thick, 3.0 * _SIGMA_FLOOR, tau)
    tau_pt = np.repeat(tau_cell, ccount)
    # the nine hypotheses' truncated squared distances at once: (npts, 9)
    d9 = np.einsum("ij,ihj->ih", xl, H_n[cid]) - np.einsum("chj,chj->ch", H_c, H_n)[cid]
    np.multiply(d9, d9, out=d9)
    np.minimum(d9, (tau_pt * tau_pt)[:, None], out=d9)
    score = np.where(H_ok, np.add.reduceat(d9, cstart, axis=0), np.inf)
    del d9
    best = np.argmin(score, axis=1)
    ar = np.arange(nc)
    c_cur, n_cur = H_c[ar, best], H_n[ar, best]
    k_sig = float(cfg.features.inlier_sigma)
    band = tau_cell
    # robust refit: scale from the current plane's inliers first, then PCA of the new inliers
    for _ in range(_REFIT_ITERATIONS):
        ad = np.abs(_dist(xl, c_cur, n_cur, ccount))
        # scale from twice the band: a too-tight band grows ~3.7x per iteration
        near = ad <= np.repeat(np.minimum(2.0 * band, tau), ccount)
        med = _grouped_median(ad, near, cid, nc, vmax=2.0 * v)
        sigma = np.maximum(np.where(np.isfinite(med), 1.4826 * med, np.inf), _SIGMA_FLOOR)
        band = np.minimum(k_sig * sigma, tau)
        inl = ad <= np.repeat(band, ccount)
        _, c_cur, cov = _group_moments(xl, inl.astype(float), cstart)
        ev, evec = np.linalg.eigh(cov)
        n_cur = evec[:, :, 0]
    ev = np.maximum(ev, 0.0)
    # the inlier band truncates the normal distances at k_eff sigma: undo the variance loss
    # of a truncated normal, 1 - 2 k phi(k) / (2 Phi(k) - 1), so that l3 estimates the noise
    k_eff = np.clip(band / sigma, 1.0, 10.0)
    ev[:, 0] /= 1.0 - 2.0 * k_eff * np.exp(-0.5 * k_eff**2) / np.sqrt(2.0 * np.pi) / erf(k_eff / np.sqrt(2.0))
    mean = c_cur
    ad = np.abs(_dist(xl, c_cur, n_cur, ccount))
    band_pt = np.repeat(band, ccount)
    n_in = np.add.reduceat(inl.astype(np.int64), cstart)
    n_wide = np.add.reduceat((ad <= 3.0 * band_pt).astype(np.int64), cstart)
    l1, l2, l3 = ev[:, 2], ev[:, 1], ev[:, 0]
    ok = (
        (n_in >= min_pts)
        & (sigma <= cfg.features.max_thickness)
        & (l2 >= cfg.features.min_ratio * l1)
        & (np.sqrt(12.0 * l2) >= cfg.features.min_extent * v)
        & (n_in >= cfg.features.min_contrast * n_wide)
    )
    if viewpoint is not None and ok.any():
        t_off = np.bincount(cid[inl], weights=tf[gidx[inl]], minlength=nc)[ok] / n_in[ok]
        ray = (ccentre + mean)[ok] - viewpoint(t_ref + np.round(t_off).astype(np.int64))
        cos_i = np.abs(np.einsum("ij,ij->i", ray, n_cur[ok])) / np.maximum(np.linalg.norm(ray, axis=1), 1e-9)
        ok[np.flatnonzero(ok)[cos_i < np.cos(np.deg2rad(cfg.features.max_incidence_deg))]] = False
    if cfg.features.min_solidity > 0.0 and ok.any():
        cand = inl & np.repeat(ok, ccount)
        tag = np.full(X.shape[0] + 2, -1, np.int64)  # padded: tag[i + 1] for point i
        tag[gidx[cand] + 1] = cid[cand]
        gi = gidx[cand] + 1
        c_of = cid[cand]
        neighbour = (tag[gi - 1] == c_of) | (tag[gi + 1] == c_of)
        solid = np.bincount(c_of, weights=neighbour, minlength=nc) / np.maximum(n_in, 1)
        ok &= solid >= cfg.features.min_solidity

    acc_pt = np.repeat(ok, ccount)
    taken = acc_pt & inl
    n_acc = int(ok.sum())
    feat_id = np.full(nc, -1, np.int64)
    feat_id[ok] = label0 + np.arange(n_acc)
    labels[gidx[taken]] = feat_id[cid[taken]]
    t_sum = np.bincount(cid[taken], weights=tf[gidx[taken]], minlength=nc)
    res = {
        "centre": (ccentre + mean)[ok],
        "normal": n_cur[ok],
        "e1": evec[:, :, 2][ok],
        "e2": evec[:, :, 1][ok],
        "eigenvalues": np.stack([l1, l2, l3], axis=1)[ok],
        "n_points": n_in[ok],
        "t_mean": (t_sum / np.maximum(n_in, 1))[ok],
        "thickness": sigma[ok],
        "rejected": np.sort(gidx[~acc_pt]),
        "leftover": np.sort(gidx[acc_pt & ~inl]),
    }
    return res


# --------------------------------------------------------------------------- features in the scanner frame


def footprint_sigma(c_scanner: np.ndarray, n_scanner: np.ndarray, divergence: float) -> np.ndarray:
    """(m,) footprint sigma along the normal: (range * divergence / 2) * tan(incidence), m.

    range = |c_scanner| (the scanner origin at the feature time); incidence from
    cos = |n . c| / |c|, capped at 85 degrees.
    """
    r = np.linalg.norm(c_scanner, axis=1)
    cos_i = np.abs(np.einsum("ij,ij->i", n_scanner, c_scanner)) / np.maximum(r, 1e-9)
    cos_i = np.clip(cos_i, 0.0, 1.0)
    tan_i = np.minimum(np.sqrt(1.0 - cos_i**2) / np.maximum(cos_i, 1e-12), _MAX_INCIDENCE_TAN)
    out: np.ndarray = r * divergence * 0.5 * tan_i
    return out


def extract_features(
    scan: Scan,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
    cfg: LidarConfig,
    *,
    segment: int = 0,
) -> tuple[PlaneFeatures, MapPlanes]:
    """Plane features of one segment's points (scanner frame, per-point times).

    Points outside [lidar.min_range, lidar.max_range] are ignored.  The points are
    georeferenced with ``trajectory``/``mount``, planes detected in the map frame
    (:func:`detect_planes`) and each plane's centroid and normal transformed back to the
    scanner frame with the pose at its mean time; normals are oriented towards the scanner.

    Returns:
        (features, map_planes): the features, and the map-frame detection (its ``labels``
        index the scan's points; -1 for unused or range-filtered points).
    """
    x = scan.xyz
    rng = (x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) + x[:, 2] * x[:, 2]  # = np.linalg.norm(axis=1), bit for bit
    np.sqrt(rng, out=rng)
    use = (rng >= cfg.min_range) & (rng <= cfg.max_range)
    idx: slice | np.ndarray = slice(None) if use.all() else np.flatnonzero(use)  # a view when all are used
    X = georeference(scan.t_ns[idx], scan.xyz[idx], trajectory, mount)
    origin_imu = mount.l_imu_scanner[None, :]

    def viewpoint(t: np.ndarray) -> np.ndarray:
        return trajectory.imu_to_map(t, np.repeat(origin_imu, t.shape[0], axis=0))

    planes = detect_planes(X, scan.t_ns[idx], cfg, viewpoint=viewpoint)
    labels = np.full(len(scan), -1, np.int64)
    labels[idx] = planes.labels
    planes = dataclasses.replace(planes, labels=labels)
    m = len(planes)
    if m == 0:
        return PlaneFeatures.empty(), planes
    c_s, n_s = vectors_to_scanner(planes.t_ns, planes.centre, planes.normal, trajectory, mount)
    _, e1_s = vectors_to_scanner(planes.t_ns, planes.centre, planes.e1, trajectory, mount)
    _, e2_s = vectors_to_scanner(planes.t_ns, planes.centre, planes.e2, trajectory, mount)
    flip = np.einsum("ij,ij->i", n_s, c_s) > 0.0  # towards the scanner origin: n . c < 0
    n_s = np.where(flip[:, None], -n_s, n_s)
    n_s /= np.linalg.norm(n_s, axis=1, keepdims=True)
    K = mount_sensitivity(planes.labels[idx], scan.t_ns[idx], scan.xyz[idx], X, planes.t_ns, c_s, n_s,
                          trajectory, mount)
    feats = PlaneFeatures(
        t_ns=planes.t_ns,
        c_scanner=c_s,
        n_scanner=n_s,
        e1_scanner=e1_s,
        e2_scanner=e2_s,
        eigenvalues=planes.eigenvalues,
        n_points=planes.n_points,
        sigma_fp=footprint_sigma(c_s, n_s, cfg.beam_divergence),
        segment=np.full(m, int(segment), np.int64),
        cell_size=planes.cell_size,
        thickness=planes.thickness,
        mount_sensitivity=K,
        M_extraction=np.broadcast_to(mount.M_imu_scanner, (m, 3, 3)).copy(),
        l_extraction=np.broadcast_to(mount.l_imu_scanner, (m, 3)).copy(),
        R_extraction=trajectory.pose_at(planes.t_ns)[0],
        v_extraction=trajectory.velocity_at(planes.t_ns),
    )
    return feats, planes
