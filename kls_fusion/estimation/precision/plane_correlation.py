"""Variance inflation of correlated plane observations, measured from their residuals' autocorrelation.

The plane constraints of step 6 treat every feature-to-plane row as an independent observation.
Features of one object plane seen at neighbouring times share part of their errors (the same
surface roughness and beam footprint, the trajectory's vibration between knots, the sweep of
the head through the patch), so n rows carry the information of fewer independent ones.  For a
stationary series with lag-k autocorrelation rho_k, the variance of a mean of n rows is
sigma^2 / n times ``1 + 2 sum_k rho_k``; scaling each row's variance by that factor gives the
adjustment the information the rows actually carry.

The rows of each object plane are ordered by time; rho_k is pooled over all planes from the pairs
(i, i + k) of the same plane, each plane's residuals taken about their mean (a plane's own fit
leaves its residuals summing to ~0).  The sum runs over Geyer's initial positive sequence: it
stops at the first lag whose rho_k is not positive (or that has fewer than ``MIN_PAIRS`` pairs);
the inflation is never below 1.  Taken about each plane's mean, rho_k of a plane with n rows is
biased low by about (inflation / n) per lag, so on planes of 10-40 rows the figure is a lower bound
(AR(1) rows of coefficient 0.5 in planes of 30 rows: 2.0-2.5 for a true 3).
"""
from __future__ import annotations

import numpy as np

MAX_LAG = 20
MIN_PAIRS = 30
MAX_INFLATION = 10.0


def autocorrelation(r: np.ndarray, group: np.ndarray, t: np.ndarray, *, max_lag: int = MAX_LAG,
                    min_pairs: int = MIN_PAIRS) -> np.ndarray:
    """Pooled lag-k autocorrelation (k = 1 .. up to ``max_lag``) of the residuals ``r`` (n,) ordered by
    ``t`` (n,) within each ``group`` (n,) (object plane index), each group about its mean; the lags
    with fewer than ``min_pairs`` same-group pairs are left out (the array ends there)."""
    r = np.asarray(r, dtype=float)
    group = np.asarray(group)
    if r.shape[0] < 2:
        return np.zeros(0)
    o = np.lexsort((np.asarray(t), group))
    x, g = r[o], group[o]
    _, gi, cnt = np.unique(g, return_inverse=True, return_counts=True)
    x = x - (np.bincount(gi, x) / cnt)[gi]
    var = float(np.mean(x * x))
    if var <= 0.0:
        return np.zeros(0)
    out = []
    for k in range(1, max_lag + 1):
        same = g[k:] == g[:-k]
        if np.count_nonzero(same) < min_pairs:
            break
        out.append(float(np.mean(x[k:][same] * x[:-k][same]) / var))
    return np.asarray(out)


def inflation(r: np.ndarray, group: np.ndarray, t: np.ndarray, *, max_lag: int = MAX_LAG,
              min_pairs: int = MIN_PAIRS) -> float:
    """Variance inflation ``1 + 2 sum_k rho_k`` over the initial positive sequence of
    :func:`autocorrelation`, within [1, ``MAX_INFLATION``]."""
    rho = autocorrelation(r, group, t, max_lag=max_lag, min_pairs=min_pairs)
    stop = np.flatnonzero(rho <= 0.0)
    s = float(np.sum(rho[: stop[0]] if stop.size else rho))
    return float(np.clip(1.0 + 2.0 * s, 1.0, MAX_INFLATION))


def plane_inflation(rw: np.ndarray, plane: np.ndarray, t_ns: np.ndarray, k_sigma: float) -> tuple[float, float]:
    """(offset, tilt) variance inflation of plane rows from their whitened residuals ``rw`` (K, 3)
    (offset, two tilts), object plane indices ``plane`` (K,) and times ``t_ns`` (K,) int64: rows with
    every component within ``k_sigma`` (the inliers); the tilt's the mean of its two components'.
    (1, 1) with fewer than ``MIN_PAIRS`` inliers."""
    rw = np.asarray(rw, dtype=float)
    inl = np.all(np.abs(rw) < k_sigma, axis=1) if rw.size else np.zeros(0, bool)
    if np.count_nonzero(inl) < MIN_PAIRS:
        return 1.0, 1.0
    x, g, t = rw[inl], np.asarray(plane)[inl], np.asarray(t_ns)[inl]
    f = [inflation(x[:, c], g, t) for c in range(3)]
    return f[0], 0.5 * (f[1] + f[2])
