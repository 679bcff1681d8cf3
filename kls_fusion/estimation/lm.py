"""Sparse Levenberg-Marquardt on a :class:`~kls_fusion.estimation.problem.Problem`.

Each iteration solves ``(J^T W J + lambda D) dx = -J^T W r`` with ``D = diag(J^T W J)``
(MATH.md, "Solving"); W are the IRLS weights of the robust losses at the linearization
point.  The system is Jacobi-scaled first (``S H S + lambda I`` with ``S = D^-1/2``, the
same step) and factorized by sparse Cholesky (CHOLMOD via cvxopt when installed, else
SuperLU; :mod:`kls_fusion.estimation.sparse_solver`) with AMD ordering, plus one step of
iterative refinement (the matrices have condition numbers near 1e12); rotations
are updated by right perturbations (``ParameterBlock.retracted``).  lambda follows
Nielsen's gain-ratio rule.  The history (cost, lambda, step norm, gain ratio, timings per
iteration) is kept as plain dicts for report.json.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.problem import Evaluation, Problem
from kls_fusion.estimation.sparse_solver import SpdFactorizer


@dataclass(frozen=True)
class LmOptions:
    """max_iterations; tolerance: stop when the relative cost decrease is below it;
    lambda_init: initial damping relative to the Jacobi-scaled diagonal (which is 1).  The
    default 0 starts with Gauss-Newton steps: Marquardt's diag(H) damping shrinks the soft
    global directions (a common offset of thousands of control points held only by GNSS)
    by factors of thousands even at lambda = 1e-9, so damping starts only after a rejected
    step (at lambda_restart) and returns to 0 below lambda_min; refinement_steps: iterative
    refinement of each linear solve; max_rejections: consecutive rejected steps before
    giving up; final_normal_equations: return H and g (for covariances)."""

    max_iterations: int = 20
    tolerance: float = 1e-6
    lambda_init: float = 0.0
    lambda_min: float = 1e-14
    lambda_restart: float = 1e-12
    refinement_steps: int = 1
    lambda_max: float = 1e8
    max_rejections: int = 8
    final_normal_equations: bool = True
    exact_final_information: bool = False  # re-linearize at the final point for H (else reuse the last)


@dataclass
class LmResult:
    """converged; reason; final cost; history (list of dicts); final evaluation; the normal
    matrix H = J^T W J (CSC, n_free x n_free) and gradient g of the last linearization (one
    converged step -- a relative cost change below the tolerance -- before the final point,
    unless ``exact_final_information``)."""

    converged: bool
    reason: str
    cost: float
    initial_cost: float
    iterations: int
    history: list[dict[str, Any]] = field(default_factory=list)
    evaluation: Evaluation | None = None
    H: sp.csc_matrix | None = None
    g: np.ndarray | None = None
    factorizer: Any = None  # the SpdFactorizer of the iterations (pattern of the scaled H)

    def summary(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "reason": self.reason,
            "iterations": self.iterations,
            "initial_cost": self.initial_cost,
            "final_cost": self.cost,
            "history": self.history,
        }


def normal_equations(J: sp.csr_matrix, r: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """H = J^T J (CSC) and g = J^T r."""
    Jt = J.T.tocsr()
    H = Jt @ J
    # H is symmetric: its CSR arrays are its CSC arrays (no conversion)
    H = sp.csc_matrix((H.data, H.indices, H.indptr), shape=H.shape)
    H.sort_indices()
    return H, Jt @ r


def scaled(H: sp.csc_matrix, S: np.ndarray, lam: float = 0.0) -> sp.csc_matrix:
    """S H S + lam I (CSC, same pattern) for a CSC matrix with all diagonal entries present."""
    data = H.data * S[H.indices]
    data *= np.repeat(S, np.diff(H.indptr))
    out = sp.csc_matrix((data, H.indices, H.indptr), shape=H.shape)
    if lam:
        out.setdiag(out.diagonal() + lam)
    return out


def factorize(A: sp.spmatrix) -> Any:
    """A factorization object with ``.solve(b)`` of a symmetric positive definite sparse A."""
    return SpdFactorizer().factor(A)  # noqa: used by tests and other modules


def solve_refined(A: Any, lu: Any, b: np.ndarray, steps: int) -> np.ndarray:
    """x with A x = b from the factorization ``lu``, improved by iterative refinement.

    The GNSS/IMU normal matrix is ill-conditioned (position from double-integrated
    accelerations: condition numbers of 1e10-1e12 after Jacobi scaling), so a few
    refinement steps recover the accuracy of the soft (GNSS-determined) directions.
    """
    matvec = A if callable(A) else (lambda v: A @ v)
    x = lu.solve(b)
    for _ in range(steps):
        res = b - matvec(x)
        if not np.all(np.isfinite(res)):
            break
        x = x + lu.solve(res)
    return x


def jacobi_scale(H: sp.csc_matrix) -> np.ndarray:
    """S = 1/sqrt(diag H) with a floor for coordinates without information."""
    dg = H.diagonal()
    floor = max(float(dg.max()) * 1e-18, 1e-300) if dg.size else 1.0
    return 1.0 / np.sqrt(np.maximum(dg, floor))


def solve(problem: Problem, options: LmOptions | None = None) -> LmResult:
    """Minimize the problem's cost from its current parameter values (updated in place)."""
    opt = options or LmOptions()
    t_start = time.perf_counter()
    ev = problem.evaluate(jacobians=True)
    cost0 = cost = ev.cost
    lam = opt.lambda_init
    nu = 2.0
    history: list[dict[str, Any]] = [
        {"iteration": 0, "cost": cost, "lambda": None, "step_norm": None, "time_s": time.perf_counter() - t_start}
    ]
    converged = False
    reason = "max_iterations"
    it = 0
    H = g = None
    factorizer = SpdFactorizer()
    for it in range(1, opt.max_iterations + 1):
        t0 = time.perf_counter()
        H = g = None  # free the previous normal matrix before building the next
        J, r = problem.assemble(ev, release=True)
        H, g = normal_equations(J, r)
        del J, r
        t_asm = time.perf_counter() - t0
        S = jacobi_scale(H)
        gs = S * g
        accepted = False
        rejections = 0
        t_fact = 0.0
        t_eval = 0.0
        while rejections <= opt.max_rejections:
            tf = time.perf_counter()
            def matvec(v: np.ndarray, lam: float = lam) -> np.ndarray:  # (S H S + lam I) v
                return S * (H @ (S * v)) + lam * v

            # a numerically indefinite factorization (rounding in the near-null, GNSS-held directions
            # of ~1e6 unknowns at condition 1e10-1e12) is redone with a tiny ridge and used only as a
            # preconditioner: iterative refinement against the undamped operator recovers the step
            chol, ridge = None, 0.0
            for ridge in (0.0, 1e-12, 1e-10, 1e-8):
                try:
                    chol = factorizer.factor_scaled(H, S, lam + ridge)
                    break
                except EstimationError:
                    continue
            if chol is None:
                raise EstimationError("normal matrix is not positive definite even with a ridge of 1e-8; "
                                      "a parameter is not observable")
            y = solve_refined(matvec, chol, -gs, opt.refinement_steps if ridge == 0.0 else 10 * opt.refinement_steps + 10)
            t_fact += time.perf_counter() - tf
            dx = S * y
            pred = float(-(g @ dx) - 0.5 * dx @ (H @ dx))
            te = time.perf_counter()
            new_params = problem.retract(dx)
            try:
                ev_new = problem.evaluate(jacobians=True, params=new_params)
                new_cost = ev_new.cost
            except EstimationError:
                new_cost = np.inf  # the step left the splines' range: shrink it
            t_eval += time.perf_counter() - te
            if new_cost < cost:
                rho = (cost - new_cost) / pred if pred > 0 else 0.0
                factor = 0.1 if rho > 0.75 else max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                lam = lam * factor
                if lam < opt.lambda_min:
                    lam = 0.0
                nu = 2.0
                accepted = True
                break
            lam = min(opt.lambda_max, max(lam * nu, opt.lambda_restart))
            nu *= 2.0
            rejections += 1
        rel = (cost - new_cost) / max(cost, 1e-300) if accepted else 0.0
        history.append(
            {
                "iteration": it,
                "cost": new_cost if accepted else cost,
                "lambda": lam,
                "step_norm": float(np.linalg.norm(dx)),
                "scaled_step_norm": float(np.linalg.norm(y)),
                "gain_ratio": float(rho) if accepted else None,
                "rejected_steps": rejections,
                "time_s": time.perf_counter() - t0,
                "assemble_s": t_asm,
                "solve_s": t_fact,
                "evaluate_s": t_eval,
                "n_unknowns": int(H.shape[0]),
                "nnz_H": int(H.nnz),
            }
        )
        if not accepted:
            reason = "no_decrease"
            converged = bool(np.linalg.norm(y) < 1e-6)
            break
        problem.set_params(new_params)
        ev = ev_new
        cost = new_cost
        if rel < opt.tolerance:
            converged = True
            reason = "relative_decrease_below_tolerance"
            break
    if opt.final_normal_equations and (H is None or not converged or opt.exact_final_information):
        J, r = problem.assemble(ev, release=True)
        H, g = normal_equations(J, r)
        del J, r
    elif not opt.final_normal_equations:
        H = g = None
    for _, lin, _ in ev.parts:  # residuals are kept for statistics, Jacobians are not
        lin.blocks = []
    # else: the normal matrix of the last iteration, one converged (tiny) step before the final point
    return LmResult(converged, reason, cost, cost0, it, history, ev, H, g, factorizer)
