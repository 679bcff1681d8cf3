"""Plane features matched to control surfaces, and the residuals of a cloud's planes against them.

A feature (centre c, unit normal n, georeferenced with the current trajectory) belongs to control plane
j (normal n_j, offset d_j, outline P_j) when

* its normal is within ``max_angle_deg`` of n_j (either sense),
* its centre lies within ``max_distance`` of the plane: ``|n_j . c - d_j|``, and
* its centre, projected onto the plane, falls inside the outline grown by ``margin`` (m).

Each feature takes the nearest plane that qualifies.  The residual of a match is the signed distance
``n_j . c - d_j``; per control plane the report gives the count, mean, RMS and the normalised RMS
against the combined sigma (control sigma and the feature's own offset sigma).  The same numbers over
held-out check planes are the check-point evaluation of a run.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.io.control import ControlPlanes


@dataclass(frozen=True)
class ControlMatches:
    """feature (k,) index into the features; plane (k,) index into the control planes; residual (k,) m."""

    feature: np.ndarray
    plane: np.ndarray
    residual: np.ndarray


def _inside(poly2: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """Even-odd rule: which of pts2 (m, 2) lie inside the polygon poly2 (k, 2); vectorized over points."""
    x, y = pts2[:, 0][:, None], pts2[:, 1][:, None]
    x0, y0 = poly2[:, 0][None, :], poly2[:, 1][None, :]
    x1, y1 = np.roll(poly2[:, 0], -1)[None, :], np.roll(poly2[:, 1], -1)[None, :]
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / np.where(y1 == y0, 1e-300, y1 - y0) + x0)
    out: np.ndarray = np.count_nonzero(crosses, axis=1) % 2 == 1
    return out


def _distance_to_outline(poly2: np.ndarray, pts2: np.ndarray) -> np.ndarray:
    """Distance (m,) of points to the polygon's edges."""
    a, b = poly2, np.roll(poly2, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("mkd,kd->mk", pts2[:, None, :] - a[None], ab) / np.maximum(np.sum(ab**2, 1), 1e-300), 0, 1)
    q = a[None] + t[..., None] * ab[None]
    out: np.ndarray = np.min(np.linalg.norm(pts2[:, None, :] - q, axis=2), axis=1)
    return out


def _plane_axes(n: np.ndarray) -> np.ndarray:
    a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    out: np.ndarray = np.stack([a, np.cross(n, a)])
    return out


def match_control_planes(centres: np.ndarray, normals: np.ndarray, planes: ControlPlanes, *,
                         max_angle_deg: float = 3.0, max_distance: float = 0.15, margin: float = 0.1
                         ) -> ControlMatches:
    """Features (centres (m, 3), unit normals (m, 3), map ENU) against control planes (module docstring)."""
    c = np.asarray(centres, dtype=float)
    nf = np.asarray(normals, dtype=float)
    m, q = len(c), len(planes.ids)
    best = np.full(m, -1)
    best_dist = np.full(m, np.inf)
    cos_max = np.cos(np.radians(max_angle_deg))
    for j in range(q):  # few control planes; vectorized over the features
        nj = planes.normal[j]
        dist = c @ nj - planes.d[j]
        ok = (np.abs(nf @ nj) >= cos_max) & (np.abs(dist) <= max_distance)
        idx = np.flatnonzero(ok)
        if idx.size:
            E = _plane_axes(nj)
            poly2 = (planes.outline[j] - planes.centre[j]) @ E.T
            p2 = (c[idx] - planes.centre[j]) @ E.T
            inside = _inside(poly2, p2) | (_distance_to_outline(poly2, p2) <= margin)
            idx = idx[inside]
            closer = np.abs(dist[idx]) < best_dist[idx]
            best[idx[closer]] = j
            best_dist[idx[closer]] = np.abs(dist[idx[closer]])
    f = np.flatnonzero(best >= 0)
    res = np.einsum("kd,kd->k", c[f], planes.normal[best[f]]) - planes.d[best[f]]
    return ControlMatches(f, best[f], res)


def control_residual_report(matches: ControlMatches, planes: ControlPlanes,
                            feature_sigma: np.ndarray | None = None) -> dict[str, Any]:
    """Per control plane: matched features, mean / RMS residual (m) and RMS of the residual over the
    combined 1-sigma; plus the totals.  Planes without a match are listed with count 0."""
    per: dict[str, Any] = {}
    for j, pid in enumerate(planes.ids):
        sel = matches.plane == j
        r = matches.residual[sel]
        if not r.size:
            per[pid] = {"features": 0}
            continue
        s2 = planes.sigma[j] ** 2 + (0.0 if feature_sigma is None else np.asarray(feature_sigma)[matches.feature[sel]] ** 2)
        per[pid] = {"features": int(r.size), "mean_m": float(r.mean()), "rms_m": float(np.sqrt(np.mean(r**2))),
                    "normalized_rms": float(np.sqrt(np.mean(r**2 / s2)))}
    r = matches.residual
    total: dict[str, float] = {"features": int(r.size), "planes_matched": int(sum(1 for v in per.values() if v["features"])),
             "planes": len(planes.ids)}
    if r.size:
        total.update({"mean_m": float(r.mean()), "rms_m": float(np.sqrt(np.mean(r**2)))})
    return {"per_plane": per, "total": total}
