"""Marginal covariances and posterior samples from the final information matrix H = J^T W J.

H^-1 is never formed.  The Jacobi-scaled H is factorized (CHOLMOD; a numerically indefinite
factor gets a relative ridge rho: ``M = H + rho diag(H)``), and the softest directions are
treated exactly on a coarse basis V (:mod:`kls_fusion.estimation.solver.coarse_space`) through the
two-level decomposition, exact for any V of full column rank::

    H^-1 = V E^-1 V^T + (I - P) H^-1 (I - P)^T,    E = V^T H V,   P = V E^-1 V^T H

The first term comes from E (small and well conditioned); in the second, H^-1 is replaced by
M^-1: the ridge then acts only on the H-orthogonal complement of span(V), where no soft
direction is left.  (A plain ridged factor would pin the slow, GNSS-held directions with
its fake prior: position 1-sigma of 1 mm for 15 mm errors on the full car.)

* :meth:`Posterior.covariance` -- ``(H^-1)[cols][:, cols]`` for a few columns (calibration,
  bias knots): ``V_G E^-1 V_G^T + W^T M^-1 W`` with ``W = (I - P)^T E_G``, one solve per column;
* :meth:`Posterior.samples` -- samples of N(0, H^-1): ``V (E^-1/2 xi) + (I - P) (M^-1/2 y)``,
  one triangular solve per sample (:mod:`kls_fusion.estimation.precision.pose_sigma`).
"""
from __future__ import annotations

import warnings
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.solver.sparse_solver import SpdFactorizer, SpdSolver, jacobi_scale

RIDGES = (0.0, 1e-12, 1e-9, 1e-6)  # relative ridges tried in turn (the Jacobi-scaled H has a unit diagonal)
COLUMN_BLOCK = 16  # right-hand sides per solve in covariance()


def _factor_scaled(f: SpdFactorizer, A: sp.csc_matrix, S: np.ndarray, min_ridge: float) -> tuple[SpdSolver, float]:
    """Factor S A S + ridge I with the smallest ridge of RIDGES (>= min_ridge) that works."""
    for ridge in (r for r in RIDGES if r >= min_ridge):
        try:
            return f.factor_scaled(A, S, ridge), ridge
        except EstimationError:
            if ridge == RIDGES[-1]:
                raise
    raise EstimationError(f"no ridge of {RIDGES} at or above {min_ridge:g} left to try")


class PosteriorLike(Protocol):
    """What the covariance and pose-sigma code needs of a posterior N(x^, C) over n unknowns
    (:class:`Posterior`, :class:`~kls_fusion.estimation.precision.observability.HeldPosterior`)."""

    @property
    def n(self) -> int: ...

    @property
    def can_sample(self) -> bool: ...

    def covariance(self, cols: np.ndarray) -> np.ndarray: ...

    def samples(self, k: int, rng: np.random.Generator) -> np.ndarray: ...

    def solve(self, b: np.ndarray) -> np.ndarray: ...

    def release(self) -> None: ...


class Posterior:
    """The posterior N(x^, H^-1) of an adjustment, through a factor of H and a coarse basis.

    H (n, n) the information matrix (sparse, symmetric); V (n, r) the coarse basis or None
    (then the ridged factor alone: exact when no ridge was needed).  Call :meth:`release` when
    done (the factor is the largest object of an adjustment).
    """

    def __init__(self, H: sp.csc_matrix, solver: SpdSolver, S: np.ndarray, ridge: float,
                 V: sp.csc_matrix | None = None, backend: str = "auto") -> None:
        self._solver: SpdSolver | None = solver
        self.S = S
        self.ridge = ridge
        self.V = V
        self._E: SpdSolver | None = None
        if V is not None and V.shape[1]:
            self.HV = sp.csc_matrix(H @ V)
            E = V.T @ self.HV
            E = sp.csc_matrix(0.5 * (E + E.T))
            self.SE = jacobi_scale(E)
            self._E, e_ridge = _factor_scaled(SpdFactorizer(backend=backend), E, self.SE, 0.0)
            if e_ridge > 0.0:
                warnings.warn(f"coarse information matrix numerically indefinite: ridge {e_ridge:g}", stacklevel=2)

    @property
    def n(self) -> int:
        return int(self.S.shape[0])

    @property
    def can_sample(self) -> bool:
        """Whether :meth:`samples` works (the CHOLMOD back end)."""
        return self._live().can_whiten and (self._E is None or self._E.can_whiten)

    def _m_solve(self, b: np.ndarray) -> np.ndarray:
        """M^-1 b = S (S H S + rho I)^-1 S b for b (n, k)."""
        out: np.ndarray = self._live().solve(b * self.S[:, None]).reshape(b.shape) * self.S[:, None]
        return out

    def _e_solve(self, b: np.ndarray) -> np.ndarray:
        """E^-1 b for b (r, k)."""
        assert self._E is not None
        out: np.ndarray = self._E.solve(b * self.SE[:, None]).reshape(b.shape) * self.SE[:, None]
        return out

    def _complement(self, z: np.ndarray) -> np.ndarray:
        """(I - P) z = z - V E^-1 (HV)^T z for z (n, k)."""
        out: np.ndarray = z - self.V @ self._e_solve(np.asarray(self.HV.T @ z))
        return out

    def covariance(self, cols: np.ndarray) -> np.ndarray:
        """(k, k) block ``(H^-1)[cols][:, cols]`` for free-unknown columns ``cols`` (k,)."""
        cols = np.asarray(cols, dtype=np.int64)
        k = cols.shape[0]
        C = np.empty((k, k))
        n = self.n
        if self._E is None:
            for b0 in range(0, k, COLUMN_BLOCK):
                sel = cols[b0 : b0 + COLUMN_BLOCK]
                E_g = np.zeros((n, sel.shape[0]))
                E_g[sel, np.arange(sel.shape[0])] = 1.0
                C[:, b0 : b0 + sel.shape[0]] = self._m_solve(E_g)[cols]
            return 0.5 * (C + C.T)
        assert self.V is not None
        VG = self.V[cols, :].T.toarray()  # (r, k) = V^T E_G
        Y = self._e_solve(VG)  # E^-1 V^T E_G
        # W = (I - P)^T E_G = E_G - H V Y, X = M^-1 W (by column blocks: one n x k array alive);
        # C = V_G^T Y + W^T X = V_G^T Y + X[cols] - Y^T (HV)^T X
        X = np.empty((n, k))
        for b0 in range(0, k, COLUMN_BLOCK):
            part = slice(b0, min(b0 + COLUMN_BLOCK, k))
            W = -np.asarray(self.HV @ Y[:, part])
            W[cols[part], np.arange(W.shape[1])] += 1.0
            X[:, part] = self._m_solve(W)
        C = VG.T @ Y + X[cols] - Y.T @ np.asarray(self.HV.T @ X)
        out: np.ndarray = 0.5 * (C + C.T)
        return out

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``V E^-1 V^T b + (I - P) M^-1 (I - P)^T b`` for b (n,) or (n, k): H^-1 b on span(V)
        exactly, the ridged factor's on the rest (the LM's conjugate-gradient preconditioner)."""
        b2 = np.asarray(b, dtype=float).reshape(self.n, -1)
        if self._E is None:
            return self._m_solve(b2).reshape(b.shape)
        assert self.V is not None
        y = self._e_solve(np.asarray(self.V.T @ b2))  # E^-1 V^T b
        u = self._m_solve(b2 - np.asarray(self.HV @ y))  # M^-1 (I - P)^T b
        out: np.ndarray = (self.V @ y + self._complement(u)).reshape(b.shape)
        return out

    def samples(self, k: int, rng: np.random.Generator) -> np.ndarray:
        """(n, k) independent samples of N(0, H^-1)."""
        z = self.whiten(rng.standard_normal((self.n, k)))
        if self._E is None:
            return z
        assert self.V is not None
        coarse = self._E.solve_transpose_factor(rng.standard_normal((self.V.shape[1], k))) * self.SE[:, None]
        out: np.ndarray = self._complement(z) + self.V @ coarse
        return out

    def whiten(self, y: np.ndarray) -> np.ndarray:
        """(n, k) ``S P^T L^-T y`` for y (n, k): samples of N(0, M^-1) from y ~ N(0, I)."""
        out: np.ndarray = self._live().solve_transpose_factor(y) * self.S[:, None]
        return out

    def release(self) -> None:
        self._solver = None
        self._E = None

    def _live(self) -> SpdSolver:
        if self._solver is None:
            raise EstimationError("the posterior's factor was released")
        return self._solver


def factor_posterior(H: sp.spmatrix, *, coarse: sp.csc_matrix | None = None, backend: str = "auto",
                     factorizer: SpdFactorizer | None = None, min_ridge: float = 0.0,
                     factor: SpdSolver | None = None) -> Posterior:
    """Factorize H (Jacobi-scaled; the smallest workable ridge >= min_ridge) for :class:`Posterior`.

    coarse: the coarse basis V (see the module doc); factorizer: the LM's factorizer (its
    symbolic analysis is reused); min_ridge: the relative ridge the LM's factorizations needed;
    factor: an existing factorization of ``S H S + min_ridge I`` (the LM's last, undamped one),
    used instead of a new one.
    """
    H = sp.csc_matrix(H)
    S = jacobi_scale(H)
    f = factorizer if factorizer is not None else SpdFactorizer(backend=backend)
    solver, ridge = (factor, min_ridge) if factor is not None else _factor_scaled(f, H, S, min_ridge)
    if ridge > 0.0 and coarse is None:
        warnings.warn(f"information matrix numerically indefinite: covariances computed with a relative "
                      f"ridge of {ridge:g} and no coarse basis (soft directions too sure)", stacklevel=2)
    return Posterior(H, solver, S, ridge, coarse, backend=f.backend)


def marginal_covariance(H: sp.spmatrix, cols: np.ndarray, *, coarse: sp.csc_matrix | None = None,
                        backend: str = "auto", factorizer: SpdFactorizer | None = None,
                        min_ridge: float = 0.0) -> np.ndarray:
    """(k, k) block of H^-1 at columns ``cols`` (k,) of the free unknowns (see :class:`Posterior`)."""
    if np.asarray(cols).shape[0] == 0:
        return np.zeros((0, 0))
    post = factor_posterior(H, coarse=coarse, backend=backend, factorizer=factorizer, min_ridge=min_ridge)
    try:
        return post.covariance(cols)
    finally:
        post.release()


def sigmas(cov: np.ndarray) -> np.ndarray:
    """1-sigma (k,) of a covariance (k, k)."""
    out: np.ndarray = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return out
