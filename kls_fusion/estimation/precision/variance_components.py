"""Variance-component estimation (Helmert / Foerstner) of the observation groups of steps 3 and 6.

Groups: gyro and accelerometer rows of the IMU block, GNSS epochs per fix class (fixed, float,
single), plane offsets and plane tilts.  For a group g with (IRLS-weighted, whitened) residuals
r_g and Jacobian rows J_g, the estimate of its variance factor is

    s_g^2 = r_g^T r_g / (n_g - u_g),      u_g = tr(J_g H^-1 J_g^T)

(n_g rows; u_g the share of the unknowns the group determines, the redundancy numbers summed).
The traces come from samples z = H^-1 J^T v, v ~ N(0, I) over all rows, which are samples of
N(0, H^-1) since H = J^T J: ``u_g = E |J_g z|^2``, with a standard error below sqrt(2 u_g / k)
(k samples) -- a few units on groups of hundreds of rows.

With the splines' knots at the IMU rate the unknowns follow the IMU rows (their redundancy is
~0: Helmert's estimate is 0 / 0); the gyro and accelerometer factors then come from the samples'
own high-frequency content (:func:`imu_noise_factor`), a direct estimate that needs no iteration.  The group's sigmas are multiplied by
s_g and the problem solved again, until every factor changes by less than ``tolerance``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.estimation.residuals.gnss_residuals import GnssResidual
from kls_fusion.estimation.residuals.imu_residuals import ImuResidual
from kls_fusion.estimation.residuals.plane_block import PlaneBlock
from kls_fusion.estimation.solver.problem import Problem

SAMPLES = 24
SEED = 20261222
MIN_REDUNDANCY_FRACTION = 0.02  # a group with less redundancy (of its rows) keeps its factor
MIN_REDUNDANCY = 30.0  # ... and one with fewer redundant rows (its factor's relative error ~sqrt(2 / 30) = 26 %)
STEP_LIMIT = 10.0  # largest change of a variance factor per iteration (far from the solution the estimates are biased)
# bounds of the accumulated variance factor per group (lower, upper).  The plane groups' sigmas come
# from each feature's own point scatter (the scanner's noise floor): never scaled below it -- a
# factor below 1 there (0.14 on a 16 s car) weighs the planes over the trajectory's error they
# do not model and worsened pitch.  The GNSS sigmas are never scaled below the receiver's / the
# configured ones either: the trajectory absorbs the slow part of time-correlated GNSS errors, so
# their residuals understate them (Gauss-Markov errors of 34 s on a 30 s car: factor 0.49, the
# positions' RMS(error / sigma) 1.35); the IMU sigmas stay within 0.01-100x of the configured ones.
FACTOR_BOUNDS = {"plane_offset": (1.0, 100.0), "plane_tilt": (1.0, 100.0), "gyro": (1.0e-4, 1.0e4),
                 "accel": (1.0e-4, 1.0e4)}
DEFAULT_BOUNDS = (1.0, 100.0)  # GNSS per fix class


def factor_bounds(group: str) -> tuple[float, float]:
    """(lower, upper) bound of a group's accumulated variance factor (:data:`FACTOR_BOUNDS`)."""
    return FACTOR_BOUNDS.get(group, DEFAULT_BOUNDS)


@dataclass
class VarianceGroup:
    """Rows of one residual block: components ``comps`` of the measurements ``mask`` (None: all)."""

    name: str
    block: Any
    comps: slice
    mask: np.ndarray | None = None
    factor: float = 1.0  # variance factor applied so far (product over the iterations)


def variance_groups(prob: Problem) -> list[VarianceGroup]:
    """The observation groups of a GNSS/IMU(/LiDAR) problem."""
    out: list[VarianceGroup] = []
    for blk in prob.residuals:
        if isinstance(blk, ImuResidual):
            out += [VarianceGroup("gyro", blk, slice(0, 3)), VarianceGroup("accel", blk, slice(3, 6))]
        elif isinstance(blk, GnssResidual):
            classes = getattr(blk, "fix_class", None)
            if classes is None:
                out.append(VarianceGroup("gnss", blk, slice(0, 3)))
                continue
            classes = np.asarray(classes)
            for c in sorted(set(classes.tolist())):
                out.append(VarianceGroup(f"gnss_{c}", blk, slice(0, 3), classes == c))
        elif isinstance(blk, PlaneBlock):
            out += [VarianceGroup("plane_offset", blk, slice(0, 1)), VarianceGroup("plane_tilt", blk, slice(1, 3))]
    return out


def _rows(ev: Any, groups: list[VarianceGroup]) -> list[np.ndarray]:
    """Global rows of every group in the assembled system of the evaluation ``ev``."""
    offsets = {}
    row0 = 0
    for blk, lin, _ in ev.parts:
        offsets[id(blk)] = (row0, lin.r.shape[0], lin.r.shape[1])
        row0 += lin.r.size
    out = []
    for g in groups:
        r0, n, dim = offsets[id(g.block)]
        meas = np.arange(n) if g.mask is None else np.flatnonzero(g.mask)
        comps = np.arange(dim)[g.comps]
        out.append((r0 + meas[:, None] * dim + comps[None, :]).ravel())
    return out


def estimate(prob: Problem, posterior: Any, groups: list[VarianceGroup], *,
             samples: int = SAMPLES, seed: int = SEED) -> list[dict[str, Any]]:
    """Per group: rows n, weighted square sum omega, parameter share u, redundancy n - u and the
    variance factor omega / (n - u) (1 where the redundancy is too small), at the problem's
    current state with the posterior (H^-1) of that state."""
    ev = prob.evaluate(jacobians=True)
    J, r = prob.assemble(ev, release=True)
    rows = _rows(ev, groups)
    rng = np.random.default_rng(seed)
    h = np.zeros(J.shape[0])
    block = 8
    for b0 in range(0, samples, block):
        k = min(block, samples - b0)
        V = rng.standard_normal((J.shape[0], k))
        Z = np.asarray(posterior.solve(np.asarray(J.T @ V))).reshape(J.shape[1], k)
        h += np.sum(np.square(np.asarray(J @ Z)), axis=1)
    h /= samples
    out = []
    for g, idx in zip(groups, rows):
        n = int(idx.shape[0])
        omega = float(np.sum(r[idx] ** 2))
        u = float(np.sum(h[idx]))
        red = n - u
        ok = n > 0 and red > max(MIN_REDUNDANCY_FRACTION * n, MIN_REDUNDANCY)
        # a share of the unknowns beyond the group's rows (by more than the estimate's noise) means the
        # posterior solve is not H^-1 (a ridged, numerically indefinite factor): no estimate then
        valid = bool(red > -4.0 * np.sqrt(2.0 * max(u, 1.0) / samples))
        entry = {"group": g.name, "n": n, "omega": omega, "parameter_share": u, "redundancy": red,
                 "factor": omega / red if ok else 1.0, "estimable": bool(ok), "valid": valid, "method": "helmert"}
        if not ok and isinstance(g.block, ImuResidual):
            f = imu_noise_factor(g.block, g.name)
            if f is not None:
                entry.update(factor=f, estimable=True, method="second_difference")
        out.append(entry)
    return out


def imu_noise_factor(blk: ImuResidual, which: str) -> float | None:
    """Variance factor of the gyro (``which='gyro'``) or accelerometer white noise from the samples
    themselves: for white noise of variance s^2 per sample, the second difference
    x[k+1] - 2 x[k] + x[k-1] has variance 6 s^2, and the motion's own second difference at the
    IMU rate is far below it (0.002 rad/s at 400 Hz for the head's 150 deg/s reversals); the
    robust scale (1.4826 x median absolute value) keeps the manoeuvres' few large ones out.
    Vibration at frequencies near the IMU's Nyquist rate counts as noise, as it does for the
    spline.  Only triplets of equal stamp spacing (within 10 %) are used; None for < 30."""
    x = blk.gyro if which == "gyro" else blk.accel
    sigma = blk.sigma_gyro if which == "gyro" else blk.sigma_accel
    t = blk.t_s
    if x.shape[0] < 32:
        return None
    d1, d0 = np.diff(t)[1:], np.diff(t)[:-1]
    ok = np.abs(d1 - d0) <= 0.1 * np.maximum(d0, 1e-12)
    if np.count_nonzero(ok) < 30:
        return None
    d2 = (x[2:] - 2.0 * x[1:-1] + x[:-2])[ok]
    s2 = (1.4826 * np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)) ** 2 / 6.0  # per axis
    return float(np.mean(s2) / sigma**2)


def bounded(groups: list[VarianceGroup], factors: list[float]) -> list[float]:
    """The factors :func:`apply` would apply: each clipped so that the group's accumulated factor
    stays within :func:`factor_bounds` (1 for a group held at its bound)."""
    out = []
    for g, f in zip(groups, factors):
        lo, hi = factor_bounds(g.name)
        out.append(float(np.clip(g.factor * float(f), lo, hi) / g.factor))
    return out


def apply(prob: Problem, groups: list[VarianceGroup], factors: list[float]) -> None:
    """Multiply each group's variances by its factor (sigmas by the square root), in place; a
    plane block is replaced in ``prob.residuals`` by its scaled copy.  A factor's change per call
    is limited to ``STEP_LIMIT`` either way, and the accumulated factor to :func:`factor_bounds`."""
    by_block: dict[int, list[tuple[VarianceGroup, float]]] = {}
    for g, f in zip(groups, factors):
        f = float(np.clip(f, 1.0 / STEP_LIMIT, STEP_LIMIT))
        lo, hi = factor_bounds(g.name)
        f = float(np.clip(g.factor * f, lo, hi) / g.factor)
        by_block.setdefault(id(g.block), []).append((g, float(f)))
    for items in by_block.values():
        blk = items[0][0].block
        if isinstance(blk, ImuResidual):
            for g, f in items:
                if g.name == "gyro":
                    blk.sigma_gyro *= np.sqrt(f)
                else:
                    blk.sigma_accel *= np.sqrt(f)
        elif isinstance(blk, GnssResidual):
            scale = np.ones(blk.sqrt_info.shape[0])
            for g, f in items:
                scale[slice(None) if g.mask is None else g.mask] = 1.0 / np.sqrt(f)
            blk.sqrt_info = blk.sqrt_info * scale[:, None, None]
        elif isinstance(blk, PlaneBlock):
            by_name = {g.name: v for g, v in items}
            new = blk.scaled(float(np.sqrt(by_name.get("plane_offset", 1.0))),
                             float(np.sqrt(by_name.get("plane_tilt", 1.0))))
            prob.residuals[next(i for i, b in enumerate(prob.residuals) if b is blk)] = new
            for g, _ in items:
                g.block = new
        for g, f in items:
            g.factor *= f


def report(groups: list[VarianceGroup], last: list[dict[str, Any]] | None, iterations: int,
           converged: bool) -> dict[str, Any]:
    """``to_report()["variance_factors"]``: per group the variance factor applied (and its square
    root, the factor on the configured sigmas), the last estimate's redundancy."""
    out: dict[str, Any] = {"iterations": iterations, "converged": converged, "groups": {}}
    est = {e["group"]: e for e in (last or [])}
    for g in groups:
        e = est.get(g.name, {})
        out["groups"][g.name] = {"variance_factor": g.factor, "sigma_factor": float(np.sqrt(g.factor)),
                                 "n": e.get("n"), "redundancy": e.get("redundancy"),
                                 "estimable": e.get("estimable", True), "method": e.get("method"),
                                 "last_estimate": e.get("factor")}  # the factor still to apply (~1: settled)
    return out
