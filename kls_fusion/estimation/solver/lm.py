"""Sparse Levenberg-Marquardt on a :class:`~kls_fusion.estimation.solver.problem.Problem`.

Each iteration solves ``(J^T W J + lambda D) dx = -J^T W r`` with ``D = diag(J^T W J)``
(MATH.md, "Solving"); W are the IRLS weights of the robust losses at the linearization
point.  The system is Jacobi-scaled first (``S H S + lambda I`` with ``S = D^-1/2``, the
same step) and factorized by sparse Cholesky (CHOLMOD via cvxopt when installed, else
SuperLU; :mod:`kls_fusion.estimation.solver.sparse_solver`) with AMD ordering and used as the
preconditioner of conjugate gradients (the matrices have condition numbers near 1e12;
a factorization that is numerically indefinite gets a tiny ridge and CG removes its effect); rotations
are updated by right perturbations (``ParameterBlock.retracted``).  lambda follows
Nielsen's gain-ratio rule.  The history (cost, lambda, step norm, gain ratio, timings per
iteration) is kept as plain dicts for report.json.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.solver.covariance import Posterior
from kls_fusion.estimation.solver.problem import Evaluation, ParameterBlock, Problem, RadialCurvature
from kls_fusion.estimation.solver.sparse_solver import SpdFactorizer, SpdSolver, jacobi_scale

# an iteration that decreased the cost by less than this fraction is "near the minimum": the next CG
# step is solved accurately, and two such iterations in a row extrapolate the decrease still to come
_NEAR_RELATIVE_DECREASE = 1e-3


@dataclass(frozen=True)
class LmOptions:
    """max_iterations; tolerance: stop when the relative cost decrease is below it;
    min_decrease: stop after a step whose predicted cost decrease is below this absolute
    amount (in chi^2/2 units: 0.01 leaves a correction of ~0.14 sigma; 0 = off);
    lambda_init: initial damping relative to the Jacobi-scaled diagonal (which is 1).  The
    default 0 starts with Gauss-Newton steps: Marquardt's diag(H) damping shrinks the soft
    global directions (a common offset of thousands of control points held only by GNSS)
    by factors of thousands even at lambda = 1e-9, so damping starts only after a rejected
    step (at lambda_restart) and returns to 0 below lambda_min; cg_tolerance / cg_max_iterations: the
    step is solved by conjugate gradients preconditioned with the Cholesky factor, to this
    relative accuracy of the model decrease (see :func:`solve_pcg`) -- ``cg_tolerance_far`` in the first
    iteration and after one that decreased the cost by more than 1e-3 relative: far from the minimum an
    inexact step costs nothing (the first step of the full car run's step 3 takes the cost from 386 058 to
    3714; soft modes worth 1e-12 of that are found by the next steps); max_rejections: consecutive rejected steps before
    giving up; final_normal_equations: return H and g (for covariances).

    Both stopping rules (``tolerance`` relative, ``min_decrease`` absolute) also apply to a bound on
    the decrease still to come after a step whose quadratic model was near exact
    (:func:`model_error_decrease`), and to the decrease
    still to come, extrapolated from the last two steps near the minimum (:func:`remaining_decrease`):
    a step-3 solve whose CG steps recover the soft directions a little at a time (full car run: 2.0,
    then 0.076, then 0.008) stops after the 0.076 step, whose successors are worth 0.003 by
    extrapolation; step 6's final round (decreases 3.1, 0.64, 0.24, 0.13 at a cost of 149 306) after the
    0.24 step (0.14 to come, below 1e-6 of the cost)."""

    max_iterations: int = 20
    tolerance: float = 1e-6
    min_decrease: float = 0.0
    lambda_init: float = 0.0
    lambda_min: float = 1e-14
    lambda_restart: float = 1e-12
    cg_tolerance: float = 1e-12
    cg_tolerance_far: float = 1e-6  # the CG accuracy while far from the minimum (inexact Newton)
    cg_max_iterations: int = 50
    lambda_max: float = 1e8
    max_rejections: int = 8
    final_normal_equations: bool = True
    exact_final_information: bool = False  # re-linearize at the final point for H (else reuse the last)
    # near the minimum (the previous step decreased the cost by less than reuse_factor_below, relative)
    # keep the last Cholesky factor as the preconditioner and multiply by J^T J through J, without
    # forming the normal matrix (see solve())
    reuse_factor: bool = False
    reuse_factor_below: float = 1e-2
    reuse_factor_max_cg: int = 10  # after a step that needed more CG iterations the factor is renewed
    # while the factor is reused, the CG operator includes the robust losses' radial curvature
    # (Problem.radial_curvature: Newton steps instead of the IRLS ones, whose tail converges linearly)
    robust_curvature: bool = True


@dataclass
class LmResult:
    """converged; reason; final cost; history (list of dicts); final evaluation; the normal
    matrix H = J^T W J (CSC, n_free x n_free) and gradient g of the last factorized linearization
    (one converged step -- a relative cost change below the tolerance -- before the final point,
    or a few such steps when the last iterations reused its factor (g is None then); the final
    point itself with ``exact_final_information`` or when no such H is left); ``factor``: the
    undamped factorization of that H when it is still valid."""

    converged: bool
    reason: str
    cost: float
    initial_cost: float
    iterations: int
    history: list[dict[str, Any]] = field(default_factory=list)
    evaluation: Evaluation | None = None
    H: sp.csc_matrix | None = None
    g: np.ndarray | None = None
    factorizer: SpdFactorizer | None = None  # the factorizer of the iterations (pattern of the scaled H)
    ridge: float = 0.0  # the relative ridge the factorizations needed (0: none)
    factor: SpdSolver | None = None  # SpdSolver of S H S + ridge I for this H (S = jacobi_scale(H)) when still valid

    def summary(self) -> dict[str, Any]:
        return {
            "converged": self.converged,
            "reason": self.reason,
            "iterations": self.iterations,
            "initial_cost": self.initial_cost,
            "final_cost": self.cost,
            "history": self.history,
        }


def normal_equations(J: sp.csr_matrix, r: np.ndarray | None) -> tuple[sp.csc_matrix, np.ndarray | None]:
    """H = J^T J (CSC) and g = J^T r (None without r)."""
    Jt = J.T.tocsr()
    H = Jt @ J
    # H is symmetric: its CSR arrays are its CSC arrays (no conversion)
    H = sp.csc_matrix((H.data, H.indices, H.indptr), shape=H.shape)
    H.sort_indices()
    return H, None if r is None else Jt @ r


def scaled(H: sp.csc_matrix, S: np.ndarray, lam: float = 0.0) -> sp.csc_matrix:
    """S H S + lam I (CSC, same pattern) for a CSC matrix with all diagonal entries present."""
    data = H.data * S[H.indices]
    data *= np.repeat(S, np.diff(H.indptr))
    out = sp.csc_matrix((data, H.indices, H.indptr), shape=H.shape)
    if lam:
        out.setdiag(out.diagonal() + lam)
    return out



class Preconditioner(Protocol):
    """What :func:`solve_pcg` needs of a preconditioner: ``solve(b)`` ~ A^-1 b."""

    def solve(self, b: np.ndarray) -> np.ndarray: ...


def solve_pcg(A: Callable[[np.ndarray], np.ndarray] | sp.spmatrix, M: Preconditioner, b: np.ndarray, *,
              tol: float = 1e-12, abs_tol: float = 0.0, max_iter: int = 50) -> tuple[np.ndarray, int]:
    """x with A x = b by conjugate gradients preconditioned with the factorization ``M``.

    A: the operator v -> A v, or a matrix; M: ``M.solve(b)`` ~ A^-1 b.

    The GNSS/IMU normal matrix is ill-conditioned (position from double-integrated
    accelerations: condition numbers of 1e10-1e12 after Jacobi scaling, smallest eigenvalues
    near 1e-14).  Its Cholesky factor is then exact only up to rounding that acts like a
    ridge of about 1e-13: the step ``M.solve(b)`` misses most of the soft, GNSS-held
    directions (a common time shift of the trajectory with the IMU delay, a slow heading
    wave), and stationary iterative refinement recovers them at a rate ridge/(eigenvalue +
    ridge) per step -- on the full car run 5 % per LM iteration, a linear convergence of the
    whole adjustment.  CG with the same factor as preconditioner needs a few iterations.
    The same holds for a factorization that needed an explicit ridge (numerically indefinite).

    Stopping: CG increases the quadratic model's decrease ``q = b.x - x.A.x / 2``
    monotonically, by ``rz^2 / (2 p.A.p)`` per iteration; iterations stop when an increment
    is below ``tol`` times the decrease reached or below ``abs_tol`` (the increments of a
    well-preconditioned CG fall geometrically, so the decrease still missed is of their
    order).  A residual-norm test would stop too early: a soft mode's error hardly shows in
    the residual.
    Returns (x, iterations).
    """
    matvec = A if callable(A) else (lambda v: A @ v)
    x = M.solve(b)
    Ax = matvec(x)
    r = b - Ax
    q = float(b @ x - 0.5 * (x @ Ax))
    z = M.solve(r)
    rz = float(r @ z)
    it = 0
    if not (np.isfinite(rz) and np.isfinite(q)) or q <= 0.0:
        return x, it
    pvec = z
    while it < max_iter and rz > 0.0:
        Ap = matvec(pvec)
        pAp = float(pvec @ Ap)
        if not pAp > 0.0:  # the operator is not positive definite along pvec (rounding): stop
            break
        a = rz / pAp
        x = x + a * pvec
        r = r - a * Ap
        gain = 0.5 * a * rz
        q += gain
        it += 1
        if gain <= max(tol * q, abs_tol):
            break
        z = M.solve(r)
        rz_new = float(r @ z)
        pvec = z + (rz_new / rz) * pvec
        rz = rz_new
    return x, it


def remaining_decrease(previous: float, last: float) -> float:
    """The cost decrease still to come after two consecutive decreases ``previous`` and ``last`` of a
    linearly converging iteration: the geometric series ``last * q / (1 - q)`` with ``q = last /
    previous``; infinite unless the sequence contracts clearly (q < 1/2)."""
    if not (np.isfinite(previous) and previous > 0.0 and last >= 0.0):
        return np.inf
    q = last / previous
    return last * q / (1.0 - q) if q < 0.5 else np.inf


def model_error_decrease(gain_ratio: float, decrease: float, cg_tolerance: float) -> float:
    """A bound on the decrease still to come after a step whose quadratic model predicted the actual
    decrease with gain ratio rho and whose conjugate gradients converged (to ``cg_tolerance`` of the
    model decrease): for Newton's method the next decrease is of order (1 - rho)^2 times this one
    (the cubic terms the model missed), so ``|1 - rho|`` times it (plus what CG left) bounds it
    generously.  A robust loss's reweighting (rho 1.3-1.9 in the joint's final round) never passes;
    step 3's second iteration (rho 1.015) does, and its successor decreased the cost by 1e-3 of it."""
    return (abs(1.0 - gain_ratio) + cg_tolerance) * decrease


class _ScaledTwoLevel:
    """The two-level inverse of H (:class:`~kls_fusion.estimation.solver.covariance.Posterior`) as the CG
    preconditioner in the Jacobi-scaled variables y = x / S: (S H S)^-1 = S^-1 H^-1 S^-1."""

    def __init__(self, posterior: Posterior, S: np.ndarray) -> None:
        self.posterior = posterior
        self.S = S

    def solve(self, b: np.ndarray) -> np.ndarray:
        out: np.ndarray = self.posterior.solve(b / self.S) / self.S
        return out


@dataclass
class NormalSystem:
    """One iteration's linear system: the gradient ``g = J^T W r`` (n_free,), the Jacobi scale ``S``
    (n_free,) and either the normal matrix ``H = J^T W J`` (CSC) or, while the iteration reuses the last
    factorization, the weighted Jacobian ``J`` (CSR) itself (``H`` None): ``H v`` is then ``J^T (J v)``, or
    with the robust losses' radial ``curvature`` ``J^T C (J v)`` (the Newton Hessian; H stays the IRLS one)."""

    g: np.ndarray
    S: np.ndarray
    H: sp.csc_matrix | None = None
    J: sp.csr_matrix | None = None
    curvature: RadialCurvature | None = None

    @classmethod
    def assemble(cls, problem: Problem, ev: Evaluation, *, keep_jacobian: bool, S: np.ndarray,
                 robust_curvature: bool = False) -> NormalSystem:
        """The system at ``ev`` (its Jacobian blocks released); ``keep_jacobian``: keep J instead of
        forming H, with the scale ``S`` of the factorization that is reused; ``robust_curvature``: with
        J kept, the operator includes the losses' radial curvature."""
        J, r = problem.assemble(ev, release=True)
        if keep_jacobian:
            curv = problem.radial_curvature(ev) if robust_curvature else None
            return cls(g=J.T @ r, S=S, J=J, curvature=curv)
        H, g = normal_equations(J, r)
        del J, r
        assert g is not None
        return cls(g=g, S=jacobi_scale(H), H=H)

    def form_normal_matrix(self) -> None:
        """H from J (J released) and its Jacobi scale."""
        assert self.J is not None
        self.H = normal_equations(self.J, None)[0]
        self.J = None
        self.curvature = None
        self.S = jacobi_scale(self.H)

    @property
    def scaled_gradient(self) -> np.ndarray:
        out: np.ndarray = self.S * self.g
        return out

    def hess(self, v: np.ndarray) -> np.ndarray:
        """H v."""
        if self.H is not None:
            out: np.ndarray = self.H @ v
        else:
            assert self.J is not None
            u = self.J @ v
            if self.curvature is not None:
                u = self.curvature.apply(u)
            out = self.J.T @ u
        return out

    def scaled_operator(self, lam: float) -> Callable[[np.ndarray], np.ndarray]:
        """v -> (S H S + lam I) v."""
        S = self.S

        def matvec(v: np.ndarray) -> np.ndarray:
            out: np.ndarray = S * self.hess(S * v) + lam * v
            return out

        return matvec


@dataclass
class LMState:
    """The loop-carried state of :func:`solve`.

    ev, cost: the current point's evaluation (with Jacobians) and cost; lam, nu: the damping and
    Nielsen's growth factor; rel: the previous iteration's relative cost decrease; near_decrease: the
    previous iteration's decrease when it was already near the minimum (else inf); damped_before: an
    undamped (Gauss-Newton) step was rejected in this solve; ridge: the relative ridge the
    factorizations needed (kept once needed: the next matrices are alike); chol, chol_lam: the last
    factorization, of ``S H S + (chol_lam + ridge) I``, and prec, the preconditioner built on it;
    n_cg: the CG iterations of the last step; system: the current iteration's linear system; H_fact:
    the normal matrix ``chol`` factorizes, kept through iterations that reuse that factor;
    converged, reason: the stop.
    """

    ev: Evaluation
    cost: float
    lam: float
    nu: float = 2.0
    rel: float = 1.0
    near_decrease: float = np.inf
    damped_before: bool = False
    ridge: float = 0.0
    chol: SpdSolver | None = None
    chol_lam: float = -1.0
    prec: Preconditioner | None = None
    n_cg: int = 0
    system: NormalSystem | None = None
    H_fact: sp.csc_matrix | None = None
    converged: bool = False
    reason: str = "max_iterations"


@dataclass
class _Step:
    """The outcome of one iteration's step attempts: the last attempt's step (``dx`` and its scaled
    ``y``), its predicted decrease, the new point (``params``, ``ev``, ``cost``; cost inf when the step left
    the splines' range) and whether it was accepted, after ``rejections`` rejected attempts."""

    accepted: bool
    rejections: int
    dx: np.ndarray
    y: np.ndarray
    pred: float
    cost: float
    params: dict[str, ParameterBlock]
    ev: Evaluation | None
    rho: float
    solve_s: float
    evaluate_s: float


def _reuses_factor(opt: LmOptions, st: LMState) -> bool:
    """Near the minimum the normal matrix hardly changes between iterations: the last factor stays a
    near-exact preconditioner, and J^T J is applied through J (two sparse products per CG iteration
    instead of forming and factorizing ~1e8 non-zeros)."""
    return (opt.reuse_factor and st.chol is not None and st.chol_lam == st.lam and st.rel < opt.reuse_factor_below
            and st.n_cg <= opt.reuse_factor_max_cg)


def _linearize(problem: Problem, opt: LmOptions, st: LMState) -> None:
    """The iteration's linear system at the current point into ``st.system`` (the previous one freed
    first; its normal matrix kept as ``H_fact`` when its factor is reused)."""
    reuse = _reuses_factor(opt, st)
    previous = st.system
    H_prev = previous.H if previous is not None else None
    S_prev = previous.S if previous is not None else np.zeros(0)
    if reuse and opt.final_normal_equations and H_prev is not None:
        st.H_fact = H_prev  # with its factor it serves the covariances if the iterations end reusing it
    elif not reuse:
        st.H_fact = None
    st.system = previous = H_prev = None  # free the previous normal matrix before building the next
    st.system = NormalSystem.assemble(problem, st.ev, keep_jacobian=reuse, S=S_prev,
                                      robust_curvature=opt.robust_curvature)


def _factorize(st: LMState, system: NormalSystem, factorizer: SpdFactorizer, coarse: sp.csc_matrix | None) -> None:
    """Factor ``S H S + lam I`` into ``st.chol`` and build the step's preconditioner.

    A numerically indefinite factorization (rounding in the near-null, GNSS-held directions of ~1e6
    unknowns at condition 1e10-1e12) is redone with a tiny ridge and used only as a preconditioner:
    conjugate gradients on the undamped-by-ridge operator recover the step."""
    assert system.H is not None
    chol = None
    for ridge in (r for r in (0.0, 1e-12, 1e-10, 1e-8) if r >= st.ridge):
        try:
            chol = factorizer.factor_scaled(system.H, system.S, st.lam + ridge)
            break
        except EstimationError:
            continue
    st.chol = chol
    if chol is None:
        raise EstimationError("normal matrix is not positive definite even with a ridge of 1e-8; "
                              "a parameter is not observable")
    st.ridge, st.chol_lam = ridge, st.lam
    st.prec = None  # (the previous one's coarse products go before the new ones are formed)
    st.prec = (_ScaledTwoLevel(Posterior(system.H, chol, system.S, ridge, coarse), system.S)
               if coarse is not None and st.lam == 0.0 else chol)


def _accept(opt: LmOptions, st: LMState, rho: float) -> None:
    """Nielsen's update of the damping after an accepted step of gain ratio rho."""
    factor = 0.1 if rho > 0.75 else max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    st.lam = st.lam * factor
    if st.lam < opt.lambda_min:
        # back to Gauss-Newton -- unless an undamped step was rejected before: then the next one would
        # likely be too (a robust loss's IRLS step overshooting along a soft direction), and keeping the
        # smallest damping saves a factorization
        st.lam = opt.lambda_restart if st.damped_before else 0.0
    st.nu = 2.0


def _reject(opt: LmOptions, st: LMState) -> None:
    """The damping after a rejected step."""
    if st.lam == 0.0:
        st.damped_before = True
    st.lam = min(opt.lambda_max, max(st.lam * st.nu, opt.lambda_restart))
    st.nu *= 2.0


def _step(problem: Problem, opt: LmOptions, st: LMState, cg_tol: float, factorizer: SpdFactorizer,
          coarse: sp.csc_matrix | None) -> _Step:
    """Damped steps from the current point until one decreases the cost (or ``max_rejections``)."""
    system = st.system
    assert system is not None
    rejections = 0
    t_fact = t_eval = 0.0
    while True:
        tf = time.perf_counter()
        if system.H is None and st.chol_lam != st.lam:  # a reused factor's step was rejected: form H after all
            system.form_normal_matrix()
        if system.H is not None:
            _factorize(st, system, factorizer, coarse)
        assert st.prec is not None
        y, st.n_cg = solve_pcg(system.scaled_operator(st.lam), st.prec, -system.scaled_gradient, tol=cg_tol,
                               abs_tol=1e-3 * opt.min_decrease, max_iter=opt.cg_max_iterations)
        t_fact += time.perf_counter() - tf
        dx = system.S * y
        pred = float(-(system.g @ dx) - 0.5 * dx @ system.hess(dx))
        te = time.perf_counter()
        new_params = problem.retract(dx)
        ev_new: Evaluation | None
        try:
            ev_new = problem.evaluate(jacobians=True, params=new_params)
            new_cost = ev_new.cost
        except EstimationError:
            ev_new, new_cost = None, np.inf  # the step left the splines' range: shrink it
        t_eval += time.perf_counter() - te
        if new_cost < st.cost:
            rho = (st.cost - new_cost) / pred if pred > 0 else 0.0
            _accept(opt, st, rho)
            return _Step(True, rejections, dx, y, pred, new_cost, new_params, ev_new, rho, t_fact, t_eval)
        _reject(opt, st)
        rejections += 1
        if rejections > opt.max_rejections:
            return _Step(False, rejections, dx, y, pred, new_cost, new_params, ev_new, 0.0, t_fact, t_eval)


def _history_entry(it: int, st: LMState, step: _Step, cost_before: float, times: dict[str, float]) -> dict[str, Any]:
    system = st.system
    assert system is not None
    return {
        "iteration": it,
        "cost": step.cost if step.accepted else cost_before,
        "lambda": st.lam,
        "step_norm": float(np.linalg.norm(step.dx)),
        "scaled_step_norm": float(np.linalg.norm(step.y)),
        "gain_ratio": float(step.rho) if step.accepted else None,
        "rejected_steps": step.rejections,
        "ridge": st.ridge,
        "cg_iterations": st.n_cg,
        **times,
        "solve_s": step.solve_s,
        "evaluate_s": step.evaluate_s,
        "n_unknowns": int(system.g.shape[0]),
        "nnz_H": int(system.H.nnz) if system.H is not None else None,
        "reused_factor": system.H is None,
    }


def _stop_reason(opt: LmOptions, st: LMState, step: _Step, decrease: float, cg_tol: float) -> str | None:
    """Why the iterations stop after an accepted step (``st`` at the new point), or None.

    Both rules (``tolerance`` relative, ``min_decrease`` absolute) apply to the decrease made, to
    the one predicted, to the decrease still to come extrapolated from the last two steps near the
    minimum and to the bound after a step whose quadratic model was near exact (see :class:`LmOptions`)."""
    if st.rel < opt.tolerance:
        return "relative_decrease_below_tolerance"
    if step.pred < opt.min_decrease:
        return "decrease_below_min_decrease"
    enough = max(opt.min_decrease, opt.tolerance * step.cost)
    if remaining_decrease(st.near_decrease, decrease) < enough:
        return "remaining_decrease_below_tolerance"
    if st.n_cg < opt.cg_max_iterations and model_error_decrease(step.rho, decrease, cg_tol) < enough:
        return "quadratic_model_exact"
    return None


def _final_information(problem: Problem, opt: LmOptions, st: LMState, factorizer: SpdFactorizer
                       ) -> tuple[sp.csc_matrix | None, np.ndarray | None, SpdSolver | None]:
    """(H, g, factor) of the result (see :class:`LmResult`).

    H is None when the last iteration reused the factor: the information matrix that factor belongs to
    serves (a few tiny steps before the final point, like the last iteration's H otherwise); without it
    (or asked to) the information is formed at the final point."""
    H = st.system.H if st.system is not None else None
    g = st.system.g if st.system is not None else None
    if not opt.final_normal_equations:
        return None, None, None
    if H is None and st.H_fact is not None and st.converged and st.chol_lam == 0.0 \
            and not opt.exact_final_information:
        return st.H_fact, None, st.chol
    if H is None or not st.converged or opt.exact_final_information:
        # memory: the factor goes before the new normal matrix is formed (refactored later)
        H = g = st.system = st.chol = st.prec = None
        factorizer.release_factor()
        J, r = problem.assemble(st.ev, release=True)
        H, g = normal_equations(J, r)
        del J, r
        return H, g, None
    # the normal matrix of the last iteration, one converged (tiny) step before the final point, whose
    # undamped factorization (if it was one) serves the covariances as it is
    return H, g, st.chol if (st.chol is not None and st.chol_lam == 0.0) else None


def solve(problem: Problem, options: LmOptions | None = None,
          on_iteration: Callable[[dict[str, Any]], None] | None = None,
          factorizer: SpdFactorizer | None = None, coarse: sp.csc_matrix | None = None) -> LmResult:
    """Minimize the problem's cost from its current parameter values (updated in place).

    on_iteration: called with each iteration's history entry (progress display); factorizer: the
    ``LmResult.factorizer`` of a previous solve of a problem with the same unknowns whose normal
    matrix's pattern covers this one's (its symbolic analysis is reused), or None; coarse: a
    coarse basis of the unknowns (:mod:`kls_fusion.estimation.solver.coarse_space`) or None: the
    undamped steps' conjugate gradients are then preconditioned with the two-level inverse
    (span(coarse) exactly, the Cholesky factor on the rest), which recovers the soft, GNSS-held
    directions a ridged or rounding-limited factor misses (see :func:`solve_pcg`).

    Each iteration: the linear system at the current point (:func:`_linearize`), damped steps until
    one decreases the cost (:func:`_step`), the history entry, then the stopping rules
    (:func:`_stop_reason`); finally the information matrix of the result (:func:`_final_information`).
    """
    opt = options or LmOptions()
    t_start = time.perf_counter()
    ev = problem.evaluate(jacobians=True)
    st = LMState(ev=ev, cost=ev.cost, lam=opt.lambda_init)
    cost0 = st.cost
    history: list[dict[str, Any]] = [
        {"iteration": 0, "cost": st.cost, "lambda": None, "step_norm": None, "time_s": time.perf_counter() - t_start}
    ]
    if on_iteration is not None:
        on_iteration(history[0])
    factorizer = SpdFactorizer() if factorizer is None else factorizer
    it = 0
    for it in range(1, opt.max_iterations + 1):
        # an iteration that decreased the cost by less than 1e-3 is near the minimum: the step is solved
        # accurately (far from it an inexact Newton step costs nothing)
        cg_tol = (max(opt.cg_tolerance, opt.cg_tolerance_far) if st.rel > _NEAR_RELATIVE_DECREASE
                  else opt.cg_tolerance)
        t0 = time.perf_counter()
        _linearize(problem, opt, st)
        t_asm = time.perf_counter() - t0
        step = _step(problem, opt, st, cg_tol, factorizer, coarse)
        decrease = st.cost - step.cost if step.accepted else 0.0
        st.rel = decrease / max(st.cost, 1e-300)
        history.append(_history_entry(it, st, step, st.cost, {"time_s": time.perf_counter() - t0,
                                                               "assemble_s": t_asm}))
        if on_iteration is not None:
            on_iteration(history[-1])
        if not step.accepted:
            st.reason = "no_decrease"
            st.converged = bool(np.linalg.norm(step.y) < 1e-6)
            break
        assert step.ev is not None
        problem.set_params(step.params)
        st.ev, st.cost = step.ev, step.cost
        reason = _stop_reason(opt, st, step, decrease, cg_tol)
        if reason is not None:
            st.converged, st.reason = True, reason
            break
        st.near_decrease = decrease if st.rel < _NEAR_RELATIVE_DECREASE else np.inf
    H, g, factor = _final_information(problem, opt, st, factorizer)
    for _, lin, _ in st.ev.parts:  # residuals are kept for statistics, Jacobians are not
        lin.blocks = []
    return LmResult(st.converged, st.reason, st.cost, cost0, it, history, st.ev, H, g, factorizer, st.ridge, factor)
