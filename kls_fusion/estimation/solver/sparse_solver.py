"""Sparse symmetric positive definite solves for LM and covariances.

Two back ends behind one class:

* CHOLMOD (supernodal sparse Cholesky, AMD ordering) through ``cvxopt`` when that package
  is importable (a pip wheel with SuiteSparse inside; no system packages needed) --
  about 10x faster than SuperLU on the GNSS/IMU normal matrices;
* scipy's SuperLU (``splu`` with a symmetric minimum-degree ordering and no pivoting)
  otherwise.

With CHOLMOD the factor also gives ``P^T L^-T y`` (:meth:`SpdSolver.solve_transpose_factor`):
samples of N(0, A^-1) for the posterior (``kls_fusion.estimation.solver.covariance``).
"""
from __future__ import annotations

import zlib
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from kls_fusion.errors import EstimationError

try:  # optional fast back end
    import cvxopt
    import cvxopt.amd
    import cvxopt.cholmod

    HAVE_CHOLMOD = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_CHOLMOD = False


def jacobi_scale(H: sp.csc_matrix) -> np.ndarray:
    """S = 1/sqrt(diag H) with a floor for coordinates without information."""
    dg = H.diagonal()
    floor = max(float(dg.max()) * 1e-18, 1e-300) if dg.size else 1.0
    out: np.ndarray = 1.0 / np.sqrt(np.maximum(dg, floor))
    return out


def _lower_pattern(indptr: np.ndarray, indices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, sp.csc_matrix]:
    """Positions (in the CSC arrays) of the lower-triangle entries of a square CSC pattern with
    sorted indices, their columns (int32), and that lower pattern as a CSC matrix of int8 ones
    (same entry order)."""
    cols = np.repeat(np.arange(n, dtype=np.int32), np.diff(indptr))
    src = np.flatnonzero(indices >= cols)
    cols = cols[src]
    low_ptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))]).astype(indptr.dtype)
    return src, cols, sp.csc_matrix((np.ones(src.shape[0], np.int8), indices[src], low_ptr), shape=(n, n))


def _cvxopt_pattern(L: sp.csc_matrix, cols: np.ndarray) -> Any:
    """A cvxopt spmatrix of zeros with the pattern of L (CSC, sorted, no duplicates; ``cols`` the
    column of each entry)."""
    I = cvxopt.matrix(L.indices.astype(np.int64))
    J = cvxopt.matrix(cols.astype(np.int64))
    V = cvxopt.matrix(np.zeros(L.nnz))
    return cvxopt.spmatrix(V, I, J, L.shape)


class SpdFactorizer:
    """Factorizes a sequence of SPD matrices; with CHOLMOD the symbolic analysis is reused
    while each new matrix's pattern is a subset of the cached one (LM iterations: the
    pattern flickers where products are exactly zero or GNSS epochs cross knots as the
    delay changes; the cached pattern grows to the union).

    Elimination order: CHOLMOD's AMD (the natural time-major order is 20x slower: the bias
    knots widen its band).
    """

    def __init__(self, *, backend: str = "auto") -> None:
        if backend == "auto":
            backend = "cholmod" if HAVE_CHOLMOD else "superlu"
        if backend == "cholmod" and not HAVE_CHOLMOD:
            raise EstimationError("the CHOLMOD back end needs the 'cvxopt' package")
        self.backend = backend
        self._P: sp.csc_matrix | None = None  # the lower pattern of the cvxopt matrix (int8 ones)
        self._M: Any = None
        self._F: Any = None
        # the last full CSC pattern seen (indptr + a checksum of indices) and where its
        # lower entries go in _M.V (int32 positions; dst None = identity)
        self._indptr: np.ndarray | None = None
        self._indices_crc: tuple[int, int] | None = None
        self._src: np.ndarray | None = None  # positions in A.data of the lower entries
        self._rows_src: np.ndarray | None = None  # their rows and columns (int32)
        self._cols_src: np.ndarray | None = None
        self._diag_src: np.ndarray | None = None  # positions (in src order) of the diagonal
        self._dst: np.ndarray | None = None  # their positions in _M.V (= in _P)
        self._perm: np.ndarray | None = None  # the AMD order of the first pattern (reused as it grows)
        self.n_symbolic = 0

    def release_factor(self) -> None:
        """Drop the factorization (CHOLMOD keeps analysis and numbers in one object: both go; the
        pattern maps and the AMD order stay).  The next factor() analyses and factorizes again."""
        self._F = None

    @staticmethod
    def _crc(indices: np.ndarray) -> tuple[int, int]:
        data = np.ascontiguousarray(indices).view(np.uint8)
        # numpy's stubs declare the buffer protocol only for Python >= 3.12
        return (indices.shape[0], zlib.crc32(data))  # type: ignore[arg-type,unused-ignore]

    def _same_pattern(self, A: sp.csc_matrix) -> bool:
        return (
            self._indptr is not None
            and self._indptr.shape == A.indptr.shape
            and np.array_equal(self._indptr, A.indptr)
            and self._indices_crc == self._crc(A.indices)
        )

    def _scatter(self, vals_lower: np.ndarray) -> Any:
        """cvxopt value vector of _M from the lower-entry values (in _src order)."""
        if self._dst is None:
            return cvxopt.matrix(np.ascontiguousarray(vals_lower, dtype=float))
        assert self._P is not None
        full = np.zeros(self._P.nnz)
        full[self._dst] = vals_lower
        return cvxopt.matrix(full)

    def _symbolic(self) -> None:
        cm = cvxopt.cholmod
        n = self._M.size[0]
        self.n_symbolic += 1
        # AMD once per factorizer: a pattern that grew by a few entries (GNSS epochs and plane
        # features crossing a knot as the IMU delay changes) keeps the first pattern's order
        if self._perm is None or self._perm.shape[0] != n:
            self._perm = np.array(cvxopt.amd.order(self._M, "L"), dtype=np.int64).ravel()
        cm.options["nmethods"] = 1  # exactly this order (CHOLMOD would try orderings itself)
        self._F = cm.symbolic(self._M, p=cvxopt.matrix(self._perm), uplo="L")

    def _pattern(self, A: sp.csc_matrix) -> None:
        """Make _M's pattern cover A's lower triangle; cache where A's entries go.

        A pattern that is not a subset of the cached one grows it to the union: twice the cached
        pattern plus the new one (scipy's merge of sorted columns, int8) marks each entry as
        cached-only (2), new-only (1) or both (3); the new-only entries are added to the cvxopt
        matrix (a sparse sum keeps its structural zeros), so neither the keys of ~1e8 entries
        are searched nor the matrix rebuilt from triplets."""
        if self._same_pattern(A):
            return
        n = A.shape[0]
        A.sort_indices()
        src, cols, L = _lower_pattern(A.indptr, A.indices, n)
        dst = None  # None: L is exactly _M's pattern
        if self._P is None or self._P.shape[0] != n:
            self._M, self._F, self._P = None, None, None
            self._M = _cvxopt_pattern(L, cols)
            self._P = L
        else:
            mark = self._P * np.int8(2) + L
            if mark.nnz > self._P.nnz:  # grown
                new = np.flatnonzero(mark.data == 1)
                new_cols = np.searchsorted(mark.indptr, new, side="right") - 1
                delta = cvxopt.spmatrix(0.0, cvxopt.matrix(mark.indices[new].astype(np.int64)),
                                        cvxopt.matrix(new_cols.astype(np.int64)), (n, n))
                self._F = None
                self._M = self._M + delta
                self._P = sp.csc_matrix((np.ones(mark.nnz, np.int8), mark.indices, mark.indptr), shape=(n, n))
                if len(self._M.V) != mark.nnz:  # pragma: no cover - cvxopt dropped an entry
                    raise EstimationError("sparse pattern merge failed (cvxopt sum changed the structure)")
            if mark.nnz > L.nnz:
                dst = np.flatnonzero(mark.data & 1)
            del mark
        self._indptr, self._indices_crc = A.indptr.copy(), self._crc(A.indices)
        self._src = src.astype(np.int32) if A.nnz < 2**31 else src
        self._rows_src = L.indices.astype(np.int32)
        self._cols_src = cols
        self._diag_src = np.flatnonzero(self._rows_src == self._cols_src)
        self._dst = None if dst is None else dst.astype(np.int32)

    def _numeric(self, V: Any, n: int) -> SpdSolver:
        cm = cvxopt.cholmod
        old = dict(cm.options)
        try:
            cm.options["supernodal"] = 2
            self._M.V = V
            if self._F is None:
                self._symbolic()
            cm.numeric(self._M, self._F)
        except ArithmeticError as exc:
            raise EstimationError(f"normal matrix is not positive definite ({exc}); a parameter is not observable") from exc
        finally:
            cm.options.clear()
            cm.options.update(old)
        return SpdSolver(n, "cholmod", F=self._F)

    def factor(self, A: sp.spmatrix) -> SpdSolver:
        """Factorize A (CSC with sorted indices preferred)."""
        A = sp.csc_matrix(A)
        n = A.shape[0]
        if self.backend == "superlu":
            return SpdSolver(n, "superlu", lu=_superlu(A))
        self._pattern(A)
        return self._numeric(self._scatter(A.data[self._src]), n)

    def factor_scaled(self, H: sp.csc_matrix, S: np.ndarray, lam: float = 0.0) -> SpdSolver:
        """Factorize ``S H S + lam I`` without forming it (only the lower values are gathered)."""
        H = sp.csc_matrix(H)
        n = H.shape[0]
        if self.backend == "superlu":
            data = H.data * S[H.indices] * np.repeat(S, np.diff(H.indptr))
            A = sp.csc_matrix((data, H.indices, H.indptr), shape=H.shape)
            if lam:
                A.setdiag(A.diagonal() + lam)
            return SpdSolver(n, "superlu", lu=_superlu(A))
        self._pattern(H)
        vals = H.data[self._src]
        vals *= S[self._rows_src]
        vals *= S[self._cols_src]
        if lam:
            vals[self._diag_src] += lam
        return self._numeric(self._scatter(vals), n)


def _superlu(A: sp.csc_matrix) -> Any:
    try:
        return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    except RuntimeError as exc:
        raise EstimationError(f"normal matrix is singular ({exc}); a parameter is not observable") from exc


class SpdSolver:
    """A factorization of a symmetric positive definite matrix (n, n); see :class:`SpdFactorizer`."""

    def __init__(self, n: int, backend: str, *, lu: Any = None, F: Any = None) -> None:
        self.n = n
        self.backend = backend
        self._lu = lu
        self._F = F

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b for b (n,) or (n, k)."""
        b = np.asarray(b, dtype=float)
        if self.backend == "superlu":
            out: np.ndarray = self._lu.solve(b)
            return out
        x = cvxopt.matrix(np.array(b.reshape(self.n, -1), dtype=float, order="F"))
        cvxopt.cholmod.solve(self._F, x)
        out = np.array(x)
        return out.ravel() if b.ndim == 1 else out

    @property
    def can_whiten(self) -> bool:
        """Whether :meth:`solve_transpose_factor` is available (CHOLMOD only)."""
        return self.backend == "cholmod"

    def solve_transpose_factor(self, y: np.ndarray) -> np.ndarray:
        """(n, k) ``P^T L^-T y`` for A = P^T L L^T P and y (n, k): its columns have covariance
        A^-1 when y's are N(0, I) (CHOLMOD's supernodal LL^T; SuperLU keeps no such factor)."""
        if not self.can_whiten:
            raise EstimationError("samples of the posterior need the CHOLMOD back end (the 'cvxopt' package)")
        x = cvxopt.matrix(np.array(np.asarray(y, dtype=float).reshape(self.n, -1), order="F"))
        cvxopt.cholmod.solve(self._F, x, sys=5)  # L^T x = y
        cvxopt.cholmod.solve(self._F, x, sys=8)  # x <- P^T x (CHOLMOD's "P" system: its permutation undone)
        return np.array(x)
