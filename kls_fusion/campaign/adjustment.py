"""The campaign adjustment: one reduced correction per run, solved jointly on the object planes
that several runs observe (strip adjustment of whole runs).

Each run r is corrected by a rigid transform about its features' centroid ``o_r`` (map ENU, m):
``x' = Exp(w_r) (x - o_r) + o_r + t_r`` -- an offset ``t_r`` (its GNSS datum) and, with the
``offset_rotation`` model, a small rotation ``w_r`` (rad).  The runs' plane features (map-frame
centres and normals through each run's final trajectory) are grouped into object planes across
runs with :func:`kls_fusion.lidar.correspondences.group_features` (every run's segments kept
apart).  A feature ``i`` of run r on object plane p gives the residual
``e_i = n_p . x'_i - d_p`` with weight ``1 / sigma_d^2``; the unknowns are ``(t_r, w_r)`` per run
and ``d_p`` per plane, the normals ``n_p`` refitted each iteration.  Priors ``t_r ~ N(0,
datum_sigma^2)``, ``w_r ~ N(0, rotation_sigma^2)`` fix the datum (the runs' mean GNSS datum) where
no control is given; a control plane (``n . x = d``, 1-sigma along the normal) that an object
plane lies on adds ``n_p . c_q - d_p`` with weight ``1 / sigma_q^2``, tying the campaign to it.
The problem is linear in the increments: a few Gauss-Newton iterations of one sparse solve each.

The inter-run discrepancy of runs a and b on a shared plane p is the mean offset along ``n_p``
between their co-located features (each feature of a with the nearest of b on p within
``match_radius_m``); its RMS over the planes they share is reported per run pair before and
after the adjustment.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.lidar.correspondences import fit_planes, group_features

if TYPE_CHECKING:
    from kls_fusion.campaign.spec import AdjustmentSpec
    from kls_fusion.config import LidarConfig
    from kls_fusion.io.control import ControlPlanes

_SEGMENT_STRIDE = 1 << 32  # segment ids of run r: r * stride + segment (runs never share a segment)


@dataclass(frozen=True, eq=False)
class RunFeatures:
    """One run's plane features in the shared map frame.

    c: (m, 3) centres, m; n: (m, 3) unit normals; sigma_d: (m,) 1-sigma along the normal, m;
    segment: (m,) int64 segment ids within the run.
    """

    c: np.ndarray
    n: np.ndarray
    sigma_d: np.ndarray
    segment: np.ndarray

    def __len__(self) -> int:
        return int(self.c.shape[0])


@dataclass(frozen=True, eq=False)
class RunCorrection:
    """x' = R (x - origin) + origin + offset (map ENU, m); rotvec: R's rotation vector (rad)."""

    offset: np.ndarray
    rotvec: np.ndarray
    origin: np.ndarray

    @property
    def R(self) -> np.ndarray:
        out: np.ndarray = so3.exp(self.rotvec)
        return out

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """(n, 3) points corrected."""
        out: np.ndarray = (np.asarray(xyz, float) - self.origin) @ self.R.T + self.origin + self.offset
        return out

    def apply_normals(self, n: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.asarray(n, float) @ self.R.T
        return out

    @staticmethod
    def identity(origin: np.ndarray) -> RunCorrection:
        return RunCorrection(np.zeros(3), np.zeros(3), np.asarray(origin, float))


@dataclass(frozen=True, eq=False)
class PairDiscrepancy:
    """Runs a, b (indices): shared object planes, the RMS and the median absolute value of their
    offset difference (m) before and after."""

    a: int
    b: int
    n_planes: int
    rms_before_m: float
    rms_after_m: float
    median_before_m: float = float("nan")
    median_after_m: float = float("nan")


@dataclass(frozen=True, eq=False)
class CampaignAdjustment:
    """corrections: one per run (identity for a run without shared planes); n_shared: (R,) object
    planes each run shares with another run; pairs: the discrepancy per run pair that shares planes;
    n_planes: object planes seen by at least two runs; n_control: those tied to control planes;
    sigma_offset_m: (R, 3) posterior 1-sigma of the offsets (a-priori weights)."""

    corrections: list[RunCorrection]
    n_shared: np.ndarray
    pairs: list[PairDiscrepancy]
    n_planes: int
    n_control: int
    sigma_offset_m: np.ndarray
    iterations: int

    def rms(self, which: str) -> float:
        """The plane-weighted RMS over all run pairs, ``which`` = 'before' or 'after' (m)."""
        n = sum(p.n_planes for p in self.pairs)
        if n == 0:
            return float("nan")
        key = "rms_before_m" if which == "before" else "rms_after_m"
        return float(np.sqrt(sum(p.n_planes * getattr(p, key) ** 2 for p in self.pairs) / n))


def colocated_pairs(c: np.ndarray, run: np.ndarray, plane: np.ndarray, n_runs: int,
                    radius: float) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Per run pair (a < b): feature indices (ia, ib) -- each feature of run a with the nearest
    feature of run b on the same object plane within ``radius`` (m) -- so that a comparison of
    the two runs sees the same part of a surface that is plane only approximately."""
    from scipy.spatial import cKDTree

    out: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for b in range(n_runs):
        ib_all = np.nonzero(run == b)[0]
        if not len(ib_all):
            continue
        tree = cKDTree(c[ib_all])
        for a in range(b):
            ia = np.nonzero(run == a)[0]
            dist, k = tree.query(c[ia], distance_upper_bound=radius)
            ok = np.isfinite(dist)
            ia, ib = ia[ok], ib_all[k[ok]]
            same = plane[ia] == plane[ib]
            if same.any():
                out[(a, b)] = (ia[same], ib[same])
    return out


def pair_offsets(c: np.ndarray, n_plane: np.ndarray, plane: np.ndarray,
                 pairs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
                 ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Per run pair: (mean, spread) of the offsets (m) along the plane normal between the
    co-located features of run a and run b, one value each per object plane they share
    (``n_plane``: (P, 3)); the spread (RMS about the mean) is large where the pairs do not see
    one surface (two layers in one group), and a rigid correction leaves it unchanged."""
    out: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for key, (ia, ib) in pairs.items():
        p = plane[ia]
        delta = np.einsum("ij,ij->i", c[ia] - c[ib], n_plane[p])
        _, inverse = np.unique(p, return_inverse=True)
        count = np.bincount(inverse)
        mean = np.bincount(inverse, weights=delta) / count
        spread = np.sqrt(np.maximum(np.bincount(inverse, weights=delta**2) / count - mean**2, 0.0))
        out[key] = (mean, spread)
    return out


def _control_ties(c0: np.ndarray, n0: np.ndarray, control: ControlPlanes | None,
                  spec: AdjustmentSpec) -> tuple[np.ndarray, np.ndarray]:
    """(plane index, control index) of object planes lying on a control plane: normals within the
    angle gate, centre within the distance gate along the control normal and inside its outline's
    circumscribed circle."""
    if control is None or len(control.ids) == 0 or len(c0) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    cos_max = np.cos(np.deg2rad(spec.match_angle_deg))
    radius = np.array([np.max(np.linalg.norm(o - c, axis=1)) for o, c in zip(control.outline, control.centre)])
    along = np.abs(c0 @ control.normal.T - control.d[None, :])
    lateral = np.linalg.norm(c0[:, None, :] - control.centre[None, :, :], axis=2)
    ok = ((np.abs(n0 @ control.normal.T) >= cos_max) & (along <= spec.match_distance_m)
          & (lateral <= radius[None, :]))
    p, q = np.nonzero(ok)
    first = np.unique(p, return_index=True)[1]  # one control plane per object plane
    return p[first].astype(np.int64), q[first].astype(np.int64)


def adjust_campaign(runs: list[RunFeatures], spec: AdjustmentSpec, lidar: LidarConfig,
                    control: ControlPlanes | None = None) -> CampaignAdjustment:
    """Match object planes across ``runs`` and solve one correction per run (module docstring).

    ``lidar``: the matching settings' base (``lidar.features``, ``lidar.matching``); the campaign's
    ``match_distance_m``, ``match_angle_deg`` and ``match_radius_m`` replace the matching gates.
    """
    R = len(runs)
    if R == 0:
        raise DataError("campaign adjustment: no run to adjust")
    run = np.concatenate([np.full(len(f), r, np.int64) for r, f in enumerate(runs)])
    c = np.concatenate([f.c for f in runs]).reshape(-1, 3).astype(float)
    n = np.concatenate([f.n for f in runs]).reshape(-1, 3).astype(float)
    w = 1.0 / np.maximum(np.concatenate([f.sigma_d for f in runs]).astype(float), spec.feature_sigma_floor_m) ** 2
    origins = [f.c.mean(axis=0) if len(f) else np.zeros(3) for f in runs]
    corrections = [RunCorrection.identity(o) for o in origins]
    if len(c) == 0:
        return CampaignAdjustment(corrections, np.zeros(R, np.int64), [], 0, 0, np.zeros((R, 3)), 0)
    segment = run * _SEGMENT_STRIDE + np.concatenate([f.segment for f in runs]).astype(np.int64)
    matching = dataclasses.replace(lidar.matching, max_distance=spec.match_distance_m,
                                   max_angle_deg=spec.match_angle_deg, radius=spec.match_radius_m)
    w_n = np.full(len(c), 1.0 / np.deg2rad(1.0) ** 2)
    label = group_features(c, n, w, w_n, segment, dataclasses.replace(lidar, matching=matching))
    if spec.max_plane_extent_m > 0:  # a road or facade is plane only piecewise: cubes of this size
        cell = np.floor(c / spec.max_plane_extent_m).astype(np.int64)
        label = np.unique(np.column_stack([label, cell]), axis=0, return_inverse=True)[1].ravel().astype(np.int64)
    # object planes seen by at least two runs
    n_groups = int(label.max()) + 1
    runs_per_group = np.bincount(np.unique(label * R + run) // R, minlength=n_groups)
    keep = runs_per_group[label] >= 2
    _, plane = np.unique(label[keep], return_inverse=True)
    plane = plane.astype(np.int64)
    c, n, w, run = c[keep], n[keep], w[keep], run[keep]
    P = int(plane.max()) + 1 if len(plane) else 0
    shared = np.zeros(R, np.int64)
    if P:
        np.add.at(shared, np.unique(plane * R + run) % R, 1)
    active = shared >= spec.min_shared_planes
    c_before, n0_before = (c.copy(), fit_planes(c, n, w, w_n[: len(c)], plane, P)[1]) if P else (c, n)
    n_iter = 0
    ties_p = ties_q = np.zeros(0, np.int64)
    sigma_t = np.zeros((R, 3))
    for n_iter in range(1, spec.iterations + 1):  # noqa: B007 (the count is reported)
        if P == 0 or not active.any():
            break
        xc, nc = _corrected(corrections, c, n, run)
        c0, n0 = fit_planes(xc, nc, w, w_n[: len(c)], plane, P)
        ties_p, ties_q = _control_ties(c0, n0, control, spec)
        # Cauchy weights on the whitened plane offsets: a feature of another surface loses its pull
        r_white = np.einsum("ij,ij->i", xc - c0[plane], n0[plane]) * np.sqrt(w)
        scale = 3.0 * max(1.4826 * float(np.median(np.abs(r_white))), 1e-9)
        w_robust = w / (1.0 + (r_white / scale) ** 2)
        current = np.concatenate([np.concatenate([corr.offset, corr.rotvec]) for corr in corrections])
        dx, sigma_t = _solve(xc, n0, w_robust, run, plane, active, current, corrections, R, P,
                             spec, control, ties_p, ties_q)
        for r in np.nonzero(active)[0]:
            old = corrections[r]
            dt, dw = dx[6 * r: 6 * r + 3], dx[6 * r + 3: 6 * r + 6]
            corrections[r] = RunCorrection(old.offset + dt, _compose(dw, old.rotvec), old.origin)
        if np.max(np.abs(dx[: 6 * R])) < 1e-6:
            break
    pairs: list[PairDiscrepancy] = []
    if P:
        after_c, after_nf = _corrected(corrections, c, n, run)
        after_n = fit_planes(after_c, after_nf, w, w_n[: len(c)], plane, P)[1]
        colocated = colocated_pairs(c_before, run, plane, R, spec.match_radius_m)
        before = pair_offsets(c_before, n0_before, plane, colocated)
        after = pair_offsets(after_c, after_n, plane, colocated)
        for (a, b), (d0, spread) in sorted(before.items()):
            one_surface = spread <= spec.max_pair_spread_m
            if not one_surface.any():
                continue
            d1 = after[(a, b)][0][one_surface]
            d0 = d0[one_surface]
            pairs.append(PairDiscrepancy(a, b, int(len(d0)), float(np.sqrt(np.mean(d0**2))),
                                         float(np.sqrt(np.mean(d1**2))), float(np.median(np.abs(d0))),
                                         float(np.median(np.abs(d1)))))
    return CampaignAdjustment(corrections, shared, pairs, P, int(len(ties_p)), sigma_t, n_iter)


def _corrected(corrections: list[RunCorrection], c: np.ndarray, n: np.ndarray,
               run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every feature's centre and normal through its run's correction."""
    xc, nc = np.empty_like(c), np.empty_like(n)
    for r, corr in enumerate(corrections):
        mine = run == r
        xc[mine], nc[mine] = corr.apply(c[mine]), corr.apply_normals(n[mine])
    return xc, nc


def _compose(dw: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    out: np.ndarray = so3.log(so3.exp(dw) @ so3.exp(rotvec))
    return out


def _solve(xc: np.ndarray, n0: np.ndarray, w: np.ndarray, run: np.ndarray, plane: np.ndarray, active: np.ndarray,
           current: np.ndarray, corrections: list[RunCorrection], R: int, P: int, spec: AdjustmentSpec,
           control: ControlPlanes | None, ties_p: np.ndarray, ties_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One linearised solve: the increments (6 R + P,) [dt_r, dw_r per run, d_p per plane] and the
    offsets' 1-sigma (R, 3); ``current``: (6 R,) the corrections so far (their priors act on the total)."""
    m = len(xc)
    npl = n0[plane]
    # the lever of a rotation increment: the point before the offset, about the run's origin
    arm = xc - np.asarray([corr.origin + corr.offset for corr in corrections])[run]
    # e = n . (x + dt + dw x arm) - d: d e/d dt = n, d e/d dw = arm x n, d e/d d = -1
    blocks = [npl, np.cross(arm, npl)] if spec.model == "offset_rotation" else [npl]
    n_run = 3 * len(blocks)
    rows = np.repeat(np.arange(m), n_run + 1)
    cols = np.column_stack([6 * run[:, None] + np.arange(n_run)[None, :], (6 * R + plane)[:, None]]).ravel()
    vals = np.column_stack(blocks + [-np.ones((m, 1))]).ravel()
    resid = np.einsum("ij,ij->i", xc, npl) - np.einsum("ij,ij->i", n0, _plane_centres(xc, w, plane, P))[plane]
    # the plane offsets d_p enter as increments from n_p . c0_p
    A_rows, A_cols, A_vals, b, wt = [rows], [cols], [vals], [-resid], [w]
    k = m
    if len(ties_p) and control is not None:
        c_plane = _plane_centres(xc, w, plane, P)
        # the object plane's centre on the control plane: n_q . c_p - d_q along the control normal
        # (n_q signed like n_p, so that a change of d_p moves the centre by +1 along it)
        sign = np.where(np.einsum("ij,ij->i", control.normal[ties_q], n0[ties_p]) < 0.0, -1.0, 1.0)
        d_now = sign * (np.einsum("ij,ij->i", control.normal[ties_q], c_plane[ties_p]) - control.d[ties_q])
        target = np.zeros(len(ties_p))
        A_rows.append(k + np.arange(len(ties_p)))
        A_cols.append(6 * R + ties_p)
        A_vals.append(np.ones(len(ties_p)))
        b.append(target - d_now)
        wt.append(1.0 / np.maximum(control.sigma[ties_q], 1e-4) ** 2)
        k += len(ties_p)
    N = 6 * R + P
    A = sp.csr_matrix((np.concatenate(A_vals), (np.concatenate(A_rows), np.concatenate(A_cols))), shape=(k, N))
    W = sp.diags(np.concatenate(wt))
    prior = np.zeros(N)
    for r in range(R):
        if not active[r]:
            prior[6 * r: 6 * r + 6] = 1e12  # a run without shared planes keeps its trajectory
            continue
        prior[6 * r: 6 * r + 3] = 1.0 / spec.datum_sigma_m**2
        prior[6 * r + 3: 6 * r + 6] = (1.0 / np.deg2rad(spec.rotation_sigma_deg) ** 2
                                       if spec.model == "offset_rotation" else 1e12)
    prior[6 * R:] = 1e-6
    Nmat = (A.T @ W @ A + sp.diags(prior)).tocsc()
    rhs = A.T @ (W @ np.concatenate(b))
    rhs[: 6 * R] -= np.where(prior[: 6 * R] < 1e11, prior[: 6 * R], 0.0) * current
    x = np.asarray(spsolve(Nmat, rhs), dtype=float)
    if not np.all(np.isfinite(x)):
        raise DataError("campaign adjustment: the normal equations are singular (the shared planes do not "
                        "determine the run corrections); check campaign.adjustment")
    # posterior sigma of the offsets: diagonal blocks of the inverse, column by column
    sigma = np.zeros((R, 3))
    for r in map(int, np.nonzero(active)[0]):
        e = np.zeros((N, 3))
        e[6 * r + np.arange(3), np.arange(3)] = 1.0
        cols_inv = np.asarray(spsolve(Nmat, sp.csc_matrix(e)).todense())
        sigma[r] = np.sqrt(np.maximum(np.diag(cols_inv[6 * r: 6 * r + 3]), 0.0))
    return x, sigma


def _plane_centres(xc: np.ndarray, w: np.ndarray, plane: np.ndarray, P: int) -> np.ndarray:
    W = np.maximum(np.bincount(plane, weights=w, minlength=P), 1e-300)
    out: np.ndarray = np.stack([np.bincount(plane, weights=w * xc[:, j], minlength=P) for j in range(3)], 1) / W[:, None]
    return out
