"""Cloud accuracy and precision against voxel planes (the paper's Tables 1 and 2).

Accuracy (Table 1): the reference cloud is cut into cubic voxels (edge ``voxel``, 0.25 m);
every voxel with at least ``min_points`` points gets a PCA plane (centroid, normal =
eigenvector of the smallest eigenvalue of the point covariance).  Each evaluated point is
measured against the plane of *its* voxel (the one containing it) or, if that voxel has no
plane, against the plane of the voxel whose grid centre is nearest (scipy cKDTree).  Its
signed normal distance is kept if it is within ``max_distance`` of the plane and of that
voxel's cube; otherwise the point is skipped.  Statistics: MIN, RMSE (about zero), MAX
of the signed distances, for all kept points and the points between the 2.5/97.5 and the
5/95 percentiles of the distances.
Precision (Table 2): the same with the evaluated cloud's own voxel planes, reporting the
SD (about the mean) of the distances, all and trimmed.

Normal orientation (fixes the sign): normals within 60 deg of vertical point up; steeper
ones point horizontally towards the nearest *viewpoint* (default: the reference cloud's
centroid; pass the trajectory positions for street scenes).  Positive distance = the
evaluated point lies in front of the reference surface, on the viewer's side.

Memory and speed (choices documented here): reference planes are built once, chunk by
chunk, from per-voxel sums of 1, d, d d^T with d = x - voxel centre (float64, small
numbers, no cancellation); per chunk one argsort of the keys gives each point its voxel,
the moments are np.bincount sums, chunk partials are merged with np.add.reduceat,
and the planes come from one batched ``np.linalg.eigh`` over (m, 3, 3).  Evaluated points
are processed in chunks; their distances are kept as float32 (NaN = not evaluated; 100 M
points = 400 MB) so that the trimmed statistics are exact percentiles, and so that the
caller can colour the cloud.  Voxel keys pack three 21-bit cell indices into one int64
(+-262 km at 0.25 m around the first reference chunk).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import DataError

_BITS = 21
_HALF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
TRIM_LEVELS: tuple[tuple[str, float, float], ...] = (("all", 0.0, 100.0), ("2.5-97.5", 2.5, 97.5), ("5-95", 5.0, 95.0))
DEFAULT_VOXEL = 0.25
DEFAULT_MIN_POINTS = 16
DEFAULT_MAX_DISTANCE = 0.25
EVAL_CHUNK = 2_000_000

PointSource = np.ndarray | str | Path | Callable[[], Iterable[np.ndarray]]
"""Points to evaluate: an (n, 3) float64 array, a cloud file path (read in chunks), or a
callable returning a fresh iterable of (k, 3) chunks (called once per pass)."""


def iter_points(source: PointSource, chunk: int = EVAL_CHUNK) -> Iterator[np.ndarray]:
    """Yield (k, 3) float64 chunks of a :data:`PointSource` (a new pass on every call)."""
    if isinstance(source, np.ndarray):
        xyz = np.asarray(source, dtype=np.float64).reshape(-1, 3)
        for s in range(0, len(xyz), chunk):
            yield xyz[s : s + chunk]
        return
    if isinstance(source, (str, Path)):
        from kls_fusion.io.clouds import iter_cloud_chunks

        for part in iter_cloud_chunks(source, chunk=chunk, xyz_only=True):
            yield part.xyz
        return
    for part in source():
        yield np.asarray(part, dtype=np.float64).reshape(-1, 3)


# ------------------------------------------------------------------------------ voxel grid


@dataclass(frozen=True)
class VoxelGrid:
    """A cubic grid: cell (i, j, k) spans anchor + [i, i+1) * voxel etc.; keys pack i, j, k."""

    anchor: np.ndarray  # (3,) m
    voxel: float  # m

    def keys(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) int64 keys and (n,) bool inside-the-key-range of finite points (n, 3)."""
        keys, inside, _ = self.cells(xyz, with_local=False)
        return keys, inside

    def cells(self, xyz: np.ndarray, *, with_local: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Keys (n,), inside (n,) and local coordinates (n, 3) m of points about their cell centre.

        Points must be finite; those outside the +-2^20-cell key range get inside=False and key 0.
        """
        rel = (xyz - self.anchor) * (1.0 / self.voxel)
        f = np.floor(rel)
        local = (rel - f - 0.5) * self.voxel if with_local else None
        if len(f) and (f.min() < -_HALF or f.max() >= _HALF):
            inside = np.all((f >= -_HALF) & (f < _HALF), axis=1)
            f[~inside] = 0.0
        else:
            inside = np.ones(len(f), dtype=bool)
        ijk = f.astype(np.int64)
        ijk += _HALF
        keys = ijk[:, 0] << (2 * _BITS)
        keys |= ijk[:, 1] << _BITS
        keys |= ijk[:, 2]
        if not inside.all():
            keys[~inside] = 0
        return keys, inside, local

    def ijk(self, keys: np.ndarray) -> np.ndarray:
        """(m, 3) int64 cell indices of keys (m,)."""
        keys = np.asarray(keys, dtype=np.int64)
        return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _HALF

    def centres(self, keys: np.ndarray) -> np.ndarray:
        """(m, 3) m cell centres of keys (m,)."""
        return self.anchor + (self.ijk(keys) + 0.5) * self.voxel


@dataclass(frozen=True, eq=False)
class VoxelPlanes:
    """PCA planes of the voxels with >= min_points points.

    keys (m,) int64 sorted; centroid (m, 3) m; normal (m, 3) unit, oriented (module doc);
    eigenvalues (m, 3) m^2 ascending (l3 <= l2 <= l1 of the covariance); count (m,) int64.
    bounds (2, 3): min/max of all accumulated points; n_points: all finite points used;
    n_voxels: occupied voxels including those below min_points.
    """

    grid: VoxelGrid
    keys: np.ndarray
    centroid: np.ndarray
    normal: np.ndarray
    eigenvalues: np.ndarray
    count: np.ndarray
    min_points: int
    bounds: np.ndarray
    n_points: int
    n_voxels: int
    n_nan: int = 0
    _tree: list[Any] = field(default_factory=list, repr=False)

    def __len__(self) -> int:
        return len(self.keys)

    def tree(self) -> Any:
        """cKDTree of the plane voxels' grid centres (built on first use)."""
        if not self._tree:
            from scipy.spatial import cKDTree

            self._tree.append(cKDTree(self.grid.centres(self.keys)))
        return self._tree[0]


class PlaneAccumulator:
    """Chunked accumulation of per-voxel moments; :meth:`finish` fits the planes.

    Per voxel: n, sum(d) (3), sum(d d^T) (6 unique), d = x - cell centre.  Partial sums of
    chunks are merged when they exceed ``merge_rows`` rows, so memory stays about
    (occupied voxels + chunk) * 10 float64.
    """

    def __init__(self, voxel: float = DEFAULT_VOXEL, *, anchor: np.ndarray | None = None,
                 merge_rows: int = 4_000_000) -> None:  # fmt: skip
        if not voxel > 0:
            raise DataError(f"voxel size must be > 0, got {voxel}")
        self.voxel = float(voxel)
        self.grid: VoxelGrid | None = None if anchor is None else VoxelGrid(np.asarray(anchor, float), self.voxel)
        self._keys: list[np.ndarray] = []
        self._sums: list[np.ndarray] = []
        self._rows = 0
        self._merge_rows = merge_rows
        self.n_points = 0
        self.n_nan = 0
        self.n_outside = 0
        self._lo = np.full(3, np.inf)
        self._hi = np.full(3, -np.inf)

    def add(self, xyz: np.ndarray) -> None:
        """Accumulate points (k, 3) m; rows with NaN/inf are counted in ``n_nan`` and dropped."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        finite = np.all(np.isfinite(xyz), axis=1)
        if not finite.all():
            self.n_nan += int(np.count_nonzero(~finite))
            xyz = xyz[finite]
        if len(xyz) == 0:
            return
        if self.grid is None:
            self.grid = VoxelGrid(np.floor(xyz.min(axis=0) / self.voxel) * self.voxel, self.voxel)
        keys, inside, local = self.grid.cells(xyz)
        assert local is not None
        if not inside.all():
            self.n_outside += int(np.count_nonzero(~inside))
            keys, xyz, local = keys[inside], xyz[inside], local[inside]
        n = len(xyz)
        self.n_points += n
        self._lo = np.minimum(self._lo, xyz.min(axis=0))
        self._hi = np.maximum(self._hi, xyz.max(axis=0))
        # voxel index of every point via one sort; moments by bincount on unsorted columns
        order = np.argsort(keys)
        ks = keys[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(ks[1:], ks[:-1], out=first[1:])
        inv = np.empty(n, dtype=np.int64)
        inv[order] = np.cumsum(first) - 1
        ukeys = ks[first]
        m = len(ukeys)
        dT = np.ascontiguousarray(local.T)
        sums = np.empty((m, 10))
        sums[:, 0] = np.bincount(inv, minlength=m)
        for j in range(3):
            sums[:, 1 + j] = np.bincount(inv, weights=dT[j], minlength=m)
        col = 4
        for a in range(3):
            for b in range(a, 3):
                sums[:, col] = np.bincount(inv, weights=dT[a] * dT[b], minlength=m)
                col += 1
        self._keys.append(ukeys)
        self._sums.append(sums)
        self._rows += m
        if self._rows > self._merge_rows and len(self._keys) > 1:
            self._merge()

    def _merge(self) -> None:
        keys = np.concatenate(self._keys)
        sums = np.concatenate(self._sums)
        order = np.argsort(keys)
        ks = keys[order]
        start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        self._keys = [ks[start]]
        self._sums = [np.add.reduceat(sums[order], start, axis=0)]
        self._rows = len(start)

    def finish(self, min_points: int = DEFAULT_MIN_POINTS, *, viewpoints: np.ndarray | None = None,
               what: str = "reference") -> VoxelPlanes:  # fmt: skip
        """Fit planes to voxels with >= min_points points; DataError if there are none."""
        if min_points < 3:
            raise DataError(f"min_points must be >= 3 for a plane, got {min_points}")
        if self.n_points == 0 or self.grid is None:
            raise DataError(f"{what} cloud has no finite points ({self.n_nan} NaN/inf points dropped)")
        if len(self._keys) > 1:
            self._merge()
        keys, sums = self._keys[0], self._sums[0]
        n_voxels = len(keys)
        count = sums[:, 0]
        ok = count >= min_points
        if not ok.any():
            raise DataError(
                f"{what} cloud: none of its {n_voxels} occupied {self.voxel} m voxels has >= {min_points} points "
                f"(max {int(count.max())}); lower --min-points or use a larger --voxel"
            )
        keys, sums, count = keys[ok], sums[ok], count[ok]
        mean = sums[:, 1:4] / count[:, None]
        s = sums[:, 4:10] / count[:, None]
        cov = np.empty((len(keys), 3, 3))
        cov[:, 0, 0] = s[:, 0] - mean[:, 0] * mean[:, 0]
        cov[:, 0, 1] = cov[:, 1, 0] = s[:, 1] - mean[:, 0] * mean[:, 1]
        cov[:, 0, 2] = cov[:, 2, 0] = s[:, 2] - mean[:, 0] * mean[:, 2]
        cov[:, 1, 1] = s[:, 3] - mean[:, 1] * mean[:, 1]
        cov[:, 1, 2] = cov[:, 2, 1] = s[:, 4] - mean[:, 1] * mean[:, 2]
        cov[:, 2, 2] = s[:, 5] - mean[:, 2] * mean[:, 2]
        evals, evecs = np.linalg.eigh(cov)
        normal = evecs[:, :, 0]
        centroid = self.grid.centres(keys) + mean
        if viewpoints is None:
            viewpoints = (centroid * count[:, None]).sum(axis=0)[None] / count.sum()
        normal = orient_normals(normal, centroid, np.asarray(viewpoints, dtype=float).reshape(-1, 3))
        return VoxelPlanes(
            grid=self.grid,
            keys=keys,
            centroid=centroid,
            normal=normal,
            eigenvalues=np.maximum(evals, 0.0),
            count=count.astype(np.int64),
            min_points=int(min_points),
            bounds=np.array([self._lo, self._hi]),
            n_points=self.n_points,
            n_voxels=n_voxels,
            n_nan=self.n_nan,
        )


def orient_normals(normal: np.ndarray, centroid: np.ndarray, viewpoints: np.ndarray,
                   *, max_tilt_deg: float = 60.0) -> np.ndarray:  # fmt: skip
    """Flip normals (m, 3): up if within max_tilt_deg of vertical, else horizontally towards the
    nearest viewpoint (k, 3) of each centroid (m, 3)."""
    normal = np.array(normal, dtype=float)
    steep = np.abs(normal[:, 2]) < np.cos(np.radians(max_tilt_deg))
    flip = ~steep & (normal[:, 2] < 0.0)
    if steep.any():
        if len(viewpoints) == 1:
            to_view = viewpoints[0] - centroid[steep]
        else:
            from scipy.spatial import cKDTree

            _, j = cKDTree(viewpoints).query(centroid[steep])
            to_view = viewpoints[j] - centroid[steep]
        dot = normal[steep, 0] * to_view[:, 0] + normal[steep, 1] * to_view[:, 1]
        flip[steep] = dot < 0.0
    normal[flip] *= -1.0
    return normal


def build_voxel_planes(source: PointSource, *, voxel: float = DEFAULT_VOXEL, min_points: int = DEFAULT_MIN_POINTS,
                       viewpoints: np.ndarray | None = None, chunk: int = EVAL_CHUNK,
                       what: str = "reference") -> VoxelPlanes:  # fmt: skip
    """Voxel PCA planes of a whole point source (chunked)."""
    acc = PlaneAccumulator(voxel)
    for part in iter_points(source, chunk):
        acc.add(part)
    return acc.finish(min_points, viewpoints=viewpoints, what=what)


def plane_distances(planes: VoxelPlanes, xyz: np.ndarray, *, max_distance: float = DEFAULT_MAX_DISTANCE
                    ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Signed distances (k,) float64 m of points (k, 3) to their voxel plane (NaN = skipped) and
    the plane index (k,) int64 (-1 = none).  See the module doc for the voxel choice and the skips."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    dist = np.full(n, np.nan)
    idx = np.full(n, -1, dtype=np.int64)
    finite = np.all(np.isfinite(xyz), axis=1)
    if not finite.all():
        xyz = np.where(finite[:, None], xyz, planes.grid.anchor)
    keys, inside = planes.grid.keys(xyz)
    pos = np.searchsorted(planes.keys, keys)
    pos_c = np.minimum(pos, len(planes.keys) - 1)
    hit = finite & inside & (planes.keys[pos_c] == keys)
    idx[hit] = pos_c[hit]
    miss = np.flatnonzero(finite & ~hit)
    if len(miss):
        half = 0.5 * planes.grid.voxel
        bound = np.sqrt(3.0) * half + max_distance
        dd, j = planes.tree().query(xyz[miss], distance_upper_bound=bound)
        found = np.isfinite(dd)
        miss, j = miss[found], j[found]
        # distance from the point to the voxel's cube must be <= max_distance
        off = np.abs(xyz[miss] - planes.grid.centres(planes.keys[j])) - half
        cube = np.sqrt(np.sum(np.maximum(off, 0.0) ** 2, axis=1))
        near = cube <= max_distance
        idx[miss[near]] = j[near]
    has = idx >= 0
    i = idx[has]
    d = np.einsum("ij,ij->i", xyz[has] - planes.centroid[i], planes.normal[i])
    keep = np.abs(d) <= max_distance
    rows = np.flatnonzero(has)
    dist[rows[keep]] = d[keep]
    idx[rows[~keep]] = -1
    return dist, idx


# ------------------------------------------------------------------------------ statistics


@dataclass(frozen=True)
class DistanceStats:
    """Statistics of signed distances (m): n, min, max, mean, rmse (about zero), sd (about the mean)."""

    n: int
    min: float
    max: float
    mean: float
    rmse: float
    sd: float

    def to_dict(self) -> dict[str, float | int]:
        return {"n": self.n, "min": self.min, "max": self.max, "mean": self.mean, "rmse": self.rmse, "sd": self.sd}


def _stats(d: np.ndarray) -> DistanceStats:
    if len(d) == 0:
        nan = float("nan")
        return DistanceStats(0, nan, nan, nan, nan, nan)
    d64 = d.astype(np.float64)
    mean = float(d64.mean())
    ms = float(np.mean(d64 * d64))
    return DistanceStats(
        n=int(len(d)), min=float(d64.min()), max=float(d64.max()), mean=mean,
        rmse=float(np.sqrt(ms)), sd=float(np.sqrt(max(ms - mean * mean, 0.0))),
    )  # fmt: skip


def distance_statistics(distances: np.ndarray) -> dict[str, DistanceStats]:
    """Stats of the finite distances (NaN ignored): 'all', '2.5-97.5' and '5-95' (points between
    those percentiles of the signed distances, bounds included)."""
    d = np.asarray(distances)
    d = d[np.isfinite(d)]
    out: dict[str, DistanceStats] = {}
    if len(d) == 0:
        return {name: _stats(d) for name, _, _ in TRIM_LEVELS}
    qs = np.percentile(d.astype(np.float64), [q for _, lo, hi in TRIM_LEVELS[1:] for q in (lo, hi)])
    out["all"] = _stats(d)
    for k, (name, _, _) in enumerate(TRIM_LEVELS[1:]):
        lo, hi = qs[2 * k], qs[2 * k + 1]
        out[name] = _stats(d[(d >= lo) & (d <= hi)])
    return out


# ------------------------------------------------------------------------------ evaluations


@dataclass(frozen=True, eq=False)
class CloudEvaluation:
    """Result of evaluating a cloud: per-point signed distances (n,) float32 m (NaN = not
    evaluated, in input order), statistics by trim level, and counts.

    method: 'accuracy' | 'precision' | 'mesh'; n_points: all input rows; n_nan: rows with
    NaN/inf coordinates (dropped); n_evaluated: points with a distance; n_skipped: finite
    points without a plane within max_distance.  extra: method-specific facts.
    """

    method: str
    distances: np.ndarray
    stats: dict[str, DistanceStats]
    n_points: int
    n_nan: int
    n_evaluated: int
    n_skipped: int
    voxel: float
    min_points: int
    max_distance: float
    n_planes: int
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (without the per-point distances)."""
        return {
            "method": self.method,
            "stats": {k: v.to_dict() for k, v in self.stats.items()},
            "n_points": self.n_points,
            "n_nan": self.n_nan,
            "n_evaluated": self.n_evaluated,
            "n_skipped": self.n_skipped,
            "voxel": self.voxel,
            "min_points": self.min_points,
            "max_distance": self.max_distance,
            "n_planes": self.n_planes,
            **{k: v for k, v in self.extra.items() if not isinstance(v, np.ndarray)},
        }


def _distances_to(planes: VoxelPlanes, source: PointSource, max_distance: float, chunk: int
                  ) -> tuple[np.ndarray, int, int]:  # fmt: skip
    parts: list[np.ndarray] = []
    n_nan = 0
    n = 0
    for xyz in iter_points(source, chunk):
        n_nan += int(np.count_nonzero(~np.all(np.isfinite(xyz), axis=1)))
        d, _ = plane_distances(planes, xyz, max_distance=max_distance)
        parts.append(d.astype(np.float32))
        n += len(xyz)
    dist = np.concatenate(parts) if parts else np.zeros(0, np.float32)
    return dist, n, n_nan


def evaluate_accuracy(cloud: PointSource, reference: PointSource | VoxelPlanes, *, voxel: float = DEFAULT_VOXEL,
                      min_points: int = DEFAULT_MIN_POINTS, max_distance: float = DEFAULT_MAX_DISTANCE,
                      viewpoints: np.ndarray | None = None, chunk: int = EVAL_CHUNK) -> CloudEvaluation:  # fmt: skip
    """Paper Table 1: distances of ``cloud`` points to the reference's voxel planes.

    ``reference`` may be prebuilt :class:`VoxelPlanes` (then voxel/min_points are taken from it).
    DataError if the reference has no plane voxel, or if no cloud point lies within
    max_distance of a reference plane (no overlap), or if the cloud has no finite point.
    """
    planes = reference if isinstance(reference, VoxelPlanes) else build_voxel_planes(
        reference, voxel=voxel, min_points=min_points, viewpoints=viewpoints, chunk=chunk)  # fmt: skip
    dist, n, n_nan = _distances_to(planes, cloud, max_distance, chunk)
    return _finish("accuracy", dist, n, n_nan, planes, max_distance, "reference")


def evaluate_precision(cloud: PointSource, *, voxel: float = DEFAULT_VOXEL, min_points: int = DEFAULT_MIN_POINTS,
                       max_distance: float = DEFAULT_MAX_DISTANCE, viewpoints: np.ndarray | None = None,
                       chunk: int = EVAL_CHUNK) -> CloudEvaluation:  # fmt: skip
    """Paper Table 2: distances of the cloud's points to the cloud's own voxel planes (report the SD)."""
    planes = build_voxel_planes(cloud, voxel=voxel, min_points=min_points, viewpoints=viewpoints, chunk=chunk,
                                what="evaluated")  # fmt: skip
    dist, n, n_nan = _distances_to(planes, cloud, max_distance, chunk)
    return _finish("precision", dist, n, n_nan, planes, max_distance, "own")


def _finish(method: str, dist: np.ndarray, n: int, n_nan: int, planes: VoxelPlanes, max_distance: float,
            what: str) -> CloudEvaluation:  # fmt: skip
    return finish_evaluation(
        method, dist, n, n_nan, max_distance=max_distance, n_planes=len(planes), voxel=planes.grid.voxel,
        min_points=planes.min_points, bounds=planes.bounds, what=f"{what} planes",
        extra={"reference_points": planes.n_points, "reference_nan": planes.n_nan, "occupied_voxels": planes.n_voxels},
    )  # fmt: skip


def finish_evaluation(method: str, distances: np.ndarray, n_points: int, n_nan: int, *, max_distance: float,
                      n_planes: int, voxel: float = float("nan"), min_points: int = 0,
                      bounds: np.ndarray | None = None, what: str = "reference",
                      extra: dict[str, Any] | None = None) -> CloudEvaluation:  # fmt: skip
    """Statistics and counts of collected per-point distances (n_points,) float32 (NaN = none).

    DataError if the cloud had no finite point or no point got a distance (no overlap with
    ``what``, whose extent ``bounds`` (2, 3) is named in the message).
    """
    n, dist = n_points, distances
    if n == 0 or n == n_nan:
        raise DataError(f"evaluated cloud has no finite points ({n} rows, {n_nan} with NaN/inf)")
    n_eval = int(np.count_nonzero(np.isfinite(dist)))
    if n_eval == 0:
        extent = ("" if bounds is None else
                  f" (extent {np.round(bounds[0], 2).tolist()} .. {np.round(bounds[1], 2).tolist()})")
        raise DataError(
            f"evaluated cloud does not overlap the {what}: none of its {n - n_nan} finite points lies "
            f"within {max_distance} m of one of the {n_planes} surfaces{extent}; check CRS and offsets"
        )
    return CloudEvaluation(
        method=method,
        distances=dist,
        stats=distance_statistics(dist),
        n_points=n,
        n_nan=n_nan,
        n_evaluated=n_eval,
        n_skipped=n - n_nan - n_eval,
        voxel=float(voxel),
        min_points=int(min_points),
        max_distance=float(max_distance),
        n_planes=int(n_planes),
        extra=dict(extra or {}),
    )


# ------------------------------------------------------------------------------ tables


def format_accuracy_table(result: CloudEvaluation, *, title: str = "Table 1: accuracy vs reference") -> str:
    """Text table MIN / RMSE / MAX [mm] (and n, mean) per trim level."""
    lines = [title, f"{'subset':<10}{'n':>12}{'MIN mm':>10}{'RMSE mm':>10}{'MAX mm':>10}{'mean mm':>10}"]
    for name, st in result.stats.items():
        lines.append(f"{name:<10}{st.n:>12d}{st.min * 1e3:>10.1f}{st.rmse * 1e3:>10.1f}{st.max * 1e3:>10.1f}"
                     f"{st.mean * 1e3:>10.1f}")  # fmt: skip
    lines.append(_footer(result))
    return "\n".join(lines)


def format_precision_table(result: CloudEvaluation, *, title: str = "Table 2: precision (own voxel planes)") -> str:
    """Text table SD [mm] (and n) per trim level."""
    lines = [title, f"{'subset':<10}{'n':>12}{'SD mm':>10}"]
    for name, st in result.stats.items():
        lines.append(f"{name:<10}{st.n:>12d}{st.sd * 1e3:>10.1f}")
    lines.append(_footer(result))
    return "\n".join(lines)


def _footer(r: CloudEvaluation) -> str:
    if r.method == "mesh":
        s = (f"  exact point-to-triangle distances, max distance {r.max_distance} m; {r.n_evaluated}/{r.n_points} "
             f"points evaluated, {r.n_skipped} skipped, {r.n_planes} triangles")  # fmt: skip
    else:
        s = (f"  voxel {r.voxel} m, min {r.min_points} points, max distance {r.max_distance} m; "
             f"{r.n_evaluated}/{r.n_points} points evaluated, {r.n_skipped} skipped, {r.n_planes} planes")  # fmt: skip
    if r.n_nan:
        s += f", {r.n_nan} NaN points dropped"
    return s
