"""Marginal covariances of selected unknowns from the final information matrix H = J^T W J.

``marginal_covariance(H, cols)`` returns ``(H^-1)[cols][:, cols]``, which equals the inverse of
the Schur complement of everything else onto ``cols``.  It factorizes the Jacobi-scaled H once
with ``cols`` eliminated last; with CHOLMOD the covariance is then the inverse of the trailing
k x k block of the Cholesky factor, ``(L_ZZ L_ZZ^T)^-1`` (no extra solves); with SuperLU it
solves one right-hand side per column.  Meant for the calibration parameters (scales, delay,
lever arms) and a selection of bias knots, not for the whole trajectory.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

import warnings

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.lm import jacobi_scale
from kls_fusion.estimation.sparse_solver import SpdFactorizer


def marginal_covariance(H: sp.spmatrix, cols: np.ndarray, *, backend: str = "auto",
                        factorizer: SpdFactorizer | None = None, min_ridge: float = 0.0) -> np.ndarray:
    """(k, k) block of H^-1 at columns ``cols`` (k,) (distinct) of the free unknowns.

    factorizer: the LM's factorizer (its cached pattern is reused; only the ordering changes);
    min_ridge: the relative ridge to start with (the one the LM's factorizations needed).
    """
    H = sp.csc_matrix(H)
    cols = np.asarray(cols, dtype=np.int64)
    if cols.shape[0] == 0:
        return np.zeros((0, 0))
    S = jacobi_scale(H)
    f = factorizer.with_last(cols) if factorizer is not None else SpdFactorizer(last=cols, backend=backend)
    # the Jacobi-scaled H has a unit diagonal; a numerically indefinite factorization (rounding in
    # near-null directions of ~1e6 unknowns) is retried with a ridge of that relative size, which
    # changes the sigmas of well-determined parameters by far less than their own precision
    for ridge in (r for r in (0.0, 1e-12, 1e-9, 1e-6) if r >= min_ridge):
        try:
            Cs = f.factor_scaled(H, S, ridge).trailing_covariance()
            break
        except EstimationError:
            if ridge == 1e-6:
                raise
    if ridge > 1e-12:  # 1e-12 is rounding level for ~1e6 unknowns at condition 1e12: not worth a warning
        warnings.warn(f"information matrix numerically indefinite: marginal covariances computed with a "
                      f"relative ridge of {ridge:g}", stacklevel=2)
    return Cs * np.outer(S[cols], S[cols])  # H^-1 = S (S H S)^-1 S


def sigmas(cov: np.ndarray) -> np.ndarray:
    """1-sigma (k,) of a covariance (k, k)."""
    return np.sqrt(np.maximum(np.diag(cov), 0.0))
