"""Uniform B-splines in R^d: basis matrices, knot grid, evaluation with Jacobian blocks.

Conventions (MATH.md, "Uniform B-splines"): knot spacing ``dt`` (s), segment ``i`` covers
``[t0 + i dt, t0 + (i+1) dt)``, ``u = (t - t0)/dt - i``; order ``k`` (degree k-1) uses
control points ``i .. i+k-1``; ``B(u)^T = [1, u, ..., u^(k-1)] M_k`` with rows of ``M_k`` =
powers of u and columns = control points.  Time inside the maths is float64 seconds
relative to a reference epoch (the caller's ``t_ref_ns``).

A spline's Jacobian w.r.t. its control points is ``weights[:, l] * I`` for control point
``start + l`` (basalt style): :meth:`RdSpline.weights` returns ``(start, weights)``, and
residual code turns those into sparse Jacobian blocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from kls_fusion.errors import EstimationError


@lru_cache(maxsize=16)
def _blending(order: int) -> np.ndarray:
    k = order
    M = np.zeros((k, k))
    for s in range(k):  # control point
        for n in range(k):  # power of u
            acc = 0.0
            for l in range(s, k):
                acc += (-1) ** (l - s) * math.comb(k, l - s) * float(k - 1 - l) ** (k - 1 - n)
            M[n, s] = math.comb(k - 1, n) * acc / math.factorial(k - 1)
    M.setflags(write=False)
    return M


def basis_matrix(order: int) -> np.ndarray:
    """``M_k`` (k, k): rows = powers of u (0..k-1), columns = control points."""
    if order < 1:
        raise EstimationError(f"B-spline order must be >= 1, got {order}")
    return _blending(order)


@lru_cache(maxsize=16)
def _cumulative(order: int) -> np.ndarray:
    M = basis_matrix(order)
    C = np.cumsum(M[:, ::-1], axis=1)[:, ::-1].copy()  # C[:, j] = sum_{l >= j} M[:, l]
    C.setflags(write=False)
    return C


def cumulative_basis_matrix(order: int) -> np.ndarray:
    """``M~_k`` (k, k) with ``B~_j = sum_{l >= j} B_l`` (so column 0 is the constant 1)."""
    return _cumulative(order)


def power_derivatives(u: np.ndarray, order: int, derivative: int, dt: float) -> np.ndarray:
    """(n, k) rows ``d^r/dt^r [1, u, ..., u^(k-1)]`` with ``u = (t - t_i)/dt`` and r = derivative."""
    u = np.asarray(u, dtype=float)
    k = order
    out = np.zeros(u.shape + (k,))
    for p in range(derivative, k):
        coef = math.factorial(p) / math.factorial(p - derivative)
        out[..., p] = coef * u ** (p - derivative)
    return out / dt**derivative


def basis_weights(
    u: np.ndarray, order: int, derivative: int = 0, dt: float = 1.0, *, cumulative: bool = False
) -> np.ndarray:
    """(n, k) weights of the k control points (derivative r w.r.t. time, 1/s^r)."""
    M = cumulative_basis_matrix(order) if cumulative else basis_matrix(order)
    out: np.ndarray = power_derivatives(u, order, derivative, dt) @ M
    return out


@dataclass(frozen=True)
class KnotGrid:
    """Uniform knots: ``t0_s`` start (s, relative to the reference epoch), ``dt_s`` spacing,
    ``n_segments`` segments; the valid time range is ``[t0_s, t0_s + n_segments dt_s]``."""

    t0_s: float
    dt_s: float
    n_segments: int

    def __post_init__(self) -> None:
        if not (self.dt_s > 0.0) or self.n_segments < 1:
            raise EstimationError(f"invalid knot grid: dt_s={self.dt_s}, n_segments={self.n_segments}")

    @property
    def t_end_s(self) -> float:
        return self.t0_s + self.n_segments * self.dt_s

    def n_control(self, order: int) -> int:
        """Number of control points of an order-k spline on this grid."""
        return self.n_segments + order - 1

    def control_times(self, order: int) -> np.ndarray:
        """(m,) Greville time of each control point: where its weight peaks."""
        j = np.arange(self.n_control(order), dtype=float)
        return self.t0_s + (j - (order - 2) / 2.0) * self.dt_s

    def locate(self, t_s: np.ndarray, *, margin_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Segment index (n,) int64 and u (n,) of times t_s (s).

        Times within ``margin_s`` (default: one knot spacing) outside the range are
        extrapolated from the first/last segment; times further out raise EstimationError.
        """
        t = np.asarray(t_s, dtype=float)
        margin = self.dt_s if margin_s is None else margin_s
        if t.size:
            lo, hi = float(np.min(t)), float(np.max(t))
            if lo < self.t0_s - margin or hi > self.t_end_s + margin:
                bad = lo if lo < self.t0_s - margin else hi
                raise EstimationError(
                    f"spline evaluated at t = {bad:.6f} s, outside its range "
                    f"[{self.t0_s:.6f}, {self.t_end_s:.6f}] s"
                )
        s = (t - self.t0_s) / self.dt_s
        # times within 1e-9 knot spacings of a knot are put exactly on it (u = 0 of the
        # segment that starts there): samples stamped on knots then have exact-zero weights
        # for the control points they do not touch, which keeps the Jacobians sparse
        near = np.round(s)
        s = np.where(np.abs(s - near) < 1e-9, near, s)
        i = np.clip(np.floor(s), 0, self.n_segments - 1).astype(np.int64)
        return i, s - i


class RdSpline:
    """Uniform B-spline of order k in R^d, control points ``ctrl`` (m, d), m = n_segments + k - 1."""

    def __init__(self, grid: KnotGrid, ctrl: np.ndarray, order: int = 4) -> None:
        ctrl = np.asarray(ctrl, dtype=float)
        if ctrl.ndim != 2 or ctrl.shape[0] != grid.n_control(order):
            raise EstimationError(
                f"RdSpline order {order} on {grid.n_segments} segments needs "
                f"({grid.n_control(order)}, d) control points, got {ctrl.shape}"
            )
        self.grid = grid
        self.ctrl = ctrl
        self.order = order

    def weights(self, t_s: np.ndarray, derivative: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(start (n,), w (n, k))``: d^r value/dt^r = sum_l w[:, l] ctrl[start + l]."""
        i, u = self.grid.locate(t_s)
        return i, basis_weights(u, self.order, derivative, self.grid.dt_s)

    def evaluate(self, t_s: np.ndarray, derivative: int = 0) -> np.ndarray:
        """(n, d) value (or time derivative r, units/s^r) at times t_s (n,)."""
        i, w = self.weights(t_s, derivative)
        idx = i[:, None] + np.arange(self.order)[None, :]
        out: np.ndarray = np.einsum("nk,nkd->nd", w, self.ctrl[idx])
        return out

    def evaluate_all(self, t_s: np.ndarray, max_derivative: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
        """Values and derivatives 0..max_derivative at once: ``(start, [w_r], [value_r])``."""
        i, u = self.grid.locate(t_s)
        idx = i[:, None] + np.arange(self.order)[None, :]
        c = self.ctrl[idx]
        ws, vals = [], []
        for r in range(max_derivative + 1):
            w = basis_weights(u, self.order, r, self.grid.dt_s)
            ws.append(w)
            vals.append(np.einsum("nk,nkd->nd", w, c))
        return i, ws, vals


def fit_grid(t_start_s: float, t_end_s: float, dt_s: float, *, margin_segments: int = 0) -> KnotGrid:
    """Grid with spacing dt_s whose first knot is at ``t_start_s - margin`` and which covers t_end_s."""
    t0 = t_start_s - margin_segments * dt_s
    n = int(np.floor((t_end_s - t0) / dt_s + 1e-9)) + 1 + margin_segments
    return KnotGrid(t0, dt_s, max(n, 1))
