"""A static reference scan (TLS) as control surfaces: its points through the scan's pose, segmented into
planes.

The points (.las / .laz / .ply; .e57 when the ``pye57`` reader is installed) are in the scanner's own frame
when ``control.scan_pose`` (x, y, z m in ``control.crs``, roll, pitch, yaw deg: x_crs = R x_scan + t,
R = Rz(yaw) Ry(pitch) Rx(roll)) is given, else already in ``control.crs`` (the map frame when that is "").
They are transformed to the map frame and segmented in two stages:

1. plane patches (:func:`kls_fusion.lidar.features.detect_planes`, the kinematic features' octree of
   robust planes, ``lidar.features``; the solidity test is off: a scan's point order is not the rotating
   head's);
2. patches joined into surfaces: neighbours (centres within 1.5 cell sizes) whose normals agree within
   :data:`JOIN_ANGLE_DEG` and whose centres lie within :data:`JOIN_DISTANCE_M` of each other's plane are one
   surface (connected components); each surface's inliers are refitted (principal axes).

A surface with at least ``control.scan_min_points`` points and at most ``control.scan_max_rms`` (m) RMS off its
plane becomes a control surface: the plane, the convex hull of its points as outline, the normal towards
the scanner (the pose's origin; without a pose the points' centroid) and the 1-sigma
``max(rms / sqrt(n), control.sigma_floor)`` along the normal.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kls_fusion.config import Config, replace
from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.control import ControlPlanes, ControlPoints, ControlSet, to_map

JOIN_ANGLE_DEG = 2.0
JOIN_DISTANCE_M = 0.02


def _read_points(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".e57":
        try:
            import pye57  # type: ignore[import-not-found]
        except ImportError:
            raise DataError(f"{path}: reading E57 needs the pye57 package, which is not installed; convert the "
                            "scan to LAS, LAZ or PLY") from None
        data = pye57.E57(str(path)).read_scan(0, ignore_missing_fields=True)
        return np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]]).astype(float)
    from kls_fusion.io.clouds import read_cloud

    return read_cloud(path, xyz_only=True).xyz


def _join(centre: np.ndarray, normal: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """(m,) surface label of each patch (connected components of compatible neighbours)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    m = len(centre)
    if m == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(centre).query_pairs(1.5 * float(cell.max()), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    d = centre[j] - centre[i]
    ok = ((np.abs(np.einsum("kd,kd->k", normal[i], normal[j])) >= np.cos(np.radians(JOIN_ANGLE_DEG)))
          & (np.abs(np.einsum("kd,kd->k", normal[i], d)) <= JOIN_DISTANCE_M)
          & (np.abs(np.einsum("kd,kd->k", normal[j], d)) <= JOIN_DISTANCE_M)
          & (np.linalg.norm(d, axis=1) <= 1.5 * np.maximum(cell[i], cell[j])))
    g = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(m, m))
    _, lab = connected_components(g, directed=False)
    out: np.ndarray = lab.astype(np.int64)
    return out


def _outline(pts: np.ndarray, n: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Convex hull (k, 3) of the points projected onto the plane (n, c)."""
    from scipy.spatial import ConvexHull

    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    uv = np.column_stack([(pts - c) @ a, (pts - c) @ b])
    hull = ConvexHull(uv)
    v = uv[hull.vertices]
    out: np.ndarray = c + v[:, :1] * a + v[:, 1:] * b
    return out


def _fit(p: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
    """(unit normal towards ``viewpoint``, d, centre, RMS off the plane) of (k, 3) points."""
    c = p.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((p - c).T, bias=True))
    n = v[:, 0] if (viewpoint - c) @ v[:, 0] >= 0 else -v[:, 0]
    return n, float(n @ c), c, float(np.sqrt(max(w[0], 0.0)))


def segment_planes(xyz_map: np.ndarray, cfg: Config, viewpoint: np.ndarray) -> ControlPlanes:
    """Control surfaces of (n, 3) map points of a static scan taken from ``viewpoint`` (3,) (module docstring)."""
    from kls_fusion.lidar.features import detect_planes

    c = cfg.control
    lidar = replace(cfg, lidar={"features.min_solidity": 0.0}).lidar
    X = np.asarray(xyz_map, dtype=float)
    mp = detect_planes(X, np.zeros(len(X), np.int64), lidar)
    lab = _join(mp.centre, mp.normal, mp.cell_size)
    point_lab = np.where(mp.labels >= 0, lab[np.maximum(mp.labels, 0)] if len(lab) else -1, -1)
    keep = point_lab >= 0
    order = np.argsort(point_lab[keep], kind="stable")
    pts, pl = X[keep][order], point_lab[keep][order]
    bounds = np.flatnonzero(np.diff(pl)) + 1
    ids, outlines, normals, ds, centres, sigmas = [], [], [], [], [], []
    for group in np.split(np.arange(len(pl)), bounds):  # one iteration per surface, vectorized over its points
        if group.size < max(c.scan_min_points, 3):
            continue
        p = pts[group]
        n, d, ctr, rms = _fit(p, viewpoint)
        if rms > c.scan_max_rms:
            continue
        ids.append(f"scan-{len(ids) + 1}")
        outlines.append(_outline(p, n, ctr))
        normals.append(n)
        ds.append(d)
        centres.append(ctr)
        sigmas.append(max(rms / np.sqrt(group.size), c.sigma_floor))
    return ControlPlanes(ids, outlines, np.array(normals).reshape(-1, 3), np.array(ds, dtype=float),
                         np.array(centres).reshape(-1, 3), np.array(sigmas, dtype=float))


def scan_control(path: str | Path, frame: LocalFrame, cfg: Config, *, crs: str | None = None) -> ControlSet:
    """The control surfaces of the static scan ``path`` in map ENU (module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"static scan {p} does not exist")
    xyz = _read_points(p)
    pose = list(cfg.control.scan_pose)
    origin = np.zeros(3)
    if pose:
        R = so3.euler_zyx_to_matrix(*np.radians(pose[3:6]))
        xyz = xyz @ R.T + np.asarray(pose[:3], float)
        origin = np.asarray(pose[:3], float)
    xyz = to_map(xyz, crs, frame, str(p))
    origin = to_map(origin[None], crs, frame, f"{p} (scan_pose)")[0] if pose else xyz.mean(axis=0)
    planes = segment_planes(xyz, cfg, origin)
    if not planes.ids:
        raise DataError(f"{p}: no planar surface of >= {cfg.control.scan_min_points} points within "
                        f"{cfg.control.scan_max_rms} m RMS found in the static scan")
    return ControlSet(ControlPoints([], np.zeros((0, 3)), np.zeros(0), []), planes)
