"""Sparse LM, the SPD solvers and marginal covariances on small problems with known answers."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian, so3_local, so3_retract
from kls_fusion.estimation.solver import covariance as cov_mod
from kls_fusion.estimation.solver import lm
from kls_fusion.estimation.solver.problem import (
    JacobianBlock,
    Linearization,
    ParameterBlock,
    PriorResidual,
    Problem,
    RobustLoss,
)
from kls_fusion.estimation.solver.sparse_solver import HAVE_CHOLMOD, SpdFactorizer
from kls_fusion.estimation.spline.bspline import KnotGrid
from kls_fusion.estimation.spline.so3_spline import So3Spline
from kls_fusion.estimation.spline.trajectory import ROTATION, TrajectoryModel, spline_columns
from kls_fusion.geometry import so3

BACKENDS = ["superlu"] + (["cholmod"] if HAVE_CHOLMOD else [])


def test_numerical_jacobian_of_exp_is_right_jacobian() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        phi = rng.normal(size=3)
        J = numerical_jacobian(lambda p: so3.exp(p), phi, local=so3_local)
        assert np.allclose(J, so3.right_jacobian(phi), atol=1e-8)
    R = so3.exp(rng.normal(size=(2, 3)))
    J = numerical_jacobian(lambda X: X, R, retract=so3_retract, local=so3_local)
    assert np.allclose(J, np.eye(6), atol=1e-8)


def _random_spd(n: int, seed: int) -> sp.csc_matrix:
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=4.0 / n, random_state=rng) + sp.diags(rng.uniform(1, 2, n))
    H = (A.T @ A + sp.diags(np.full(n, 0.1))).tocsc()
    # a dense border, like the global calibration parameters
    B = sp.lil_matrix((n, n))
    B[:, -3:] = rng.normal(size=(n, 3)) * 0.1
    H = (H + B.T @ B + sp.diags(np.r_[np.zeros(n - 3), np.ones(3)])).tocsc()
    H.sort_indices()
    return H


@pytest.mark.parametrize("backend", BACKENDS)
def test_spd_solver_and_trailing_covariance_match_dense(backend: str) -> None:
    H = _random_spd(300, 1)
    dense = np.linalg.inv(H.toarray())
    b = np.random.default_rng(2).normal(size=300)
    f = SpdFactorizer(backend=backend)
    x = f.factor(H).solve(b)
    assert np.allclose(H @ x, b, atol=1e-9)
    # refactor with new values and the same pattern (symbolic reused with CHOLMOD)
    H2 = H.copy()
    H2.data = H2.data * 1.5
    x2 = f.factor(H2).solve(b)
    assert np.allclose(H2 @ x2, b, atol=1e-9)
    cols = np.array([297, 298, 299, 5, 150])
    C = cov_mod.marginal_covariance(H, cols, backend=backend)
    assert np.allclose(C, dense[np.ix_(cols, cols)], rtol=1e-8, atol=1e-12)


@pytest.mark.skipif(not HAVE_CHOLMOD, reason="the pattern cache belongs to the CHOLMOD back end (cvxopt)")
def test_cholmod_pattern_grows_to_the_union_and_reuses_its_analysis() -> None:
    H = _random_spd(300, 3)
    rng = np.random.default_rng(4)
    b = rng.normal(size=300)
    f = SpdFactorizer(backend="cholmod")
    f.factor(H)
    assert f.n_symbolic == 1
    # new entries far off the existing pattern (a feature crossing into a new knot)
    E = sp.coo_matrix((np.full(4, 0.05), ([3, 17, 250, 120], [200, 90, 5, 121])), shape=(300, 300))
    H2 = (H + E + E.T).tocsc()
    H2.sort_indices()
    x2 = f.factor(H2).solve(b)
    assert np.allclose(H2 @ x2, b, atol=1e-9)
    assert f.n_symbolic == 2
    assert f._P.nnz == sp.tril(H2).nnz  # the union of both lower patterns
    # a subset of the union (the old pattern again, new values): no new analysis
    H3 = H.copy()
    H3.data = H3.data * 2.0
    x3 = f.factor(H3).solve(b)
    assert np.allclose(H3 @ x3, b, atol=1e-9)
    # and the grown pattern itself, scaled and damped
    S = lm.jacobi_scale(H2)
    x4 = f.factor_scaled(H2, S, 0.5).solve(b)
    A4 = lm.scaled(H2, S, 0.5)
    assert np.allclose(A4 @ x4, b, atol=1e-9)
    assert f.n_symbolic == 2


@pytest.mark.parametrize("backend", BACKENDS)
def test_pcg_recovers_soft_directions_a_ridge_preconditioner_shrinks(backend: str) -> None:
    # a smoothing problem like position from accelerations: second differences (stiff) plus a few
    # absolute observations (soft); Jacobi-scaled condition near 1e13.  The step to find lies in
    # the soft directions (a drift held only by the absolute observations), as a common time shift
    # of the trajectory with the IMU delay does on a long run.
    n = 2000
    D2 = sp.diags([np.ones(n - 2), -2 * np.ones(n - 2), np.ones(n - 2)], [0, 1, 2], shape=(n - 2, n)) * 1e5
    E = sp.csr_matrix((np.ones(20), (np.arange(20), np.linspace(0, n - 1, 20).astype(int))), shape=(20, n))
    J = sp.vstack([D2, E]).tocsr()
    H = (J.T @ J).tocsc()
    H.sort_indices()
    S = lm.jacobi_scale(H)
    A = lm.scaled(H, S)
    u = np.linspace(0.0, 1.0, n)
    b = A @ ((1e3 * (u - 0.3) + 1e-3 * np.random.default_rng(4).normal(size=n)) / S)
    exact = np.linalg.solve(A.toarray(), b)

    def rel(x: np.ndarray) -> float:
        return float(np.linalg.norm(x - exact) / np.linalg.norm(exact))

    for ridge in (1e-12, 1e-9):  # rounding acts like the first, an explicit ridge like the second
        M = SpdFactorizer(backend=backend).factor_scaled(H, S, ridge)
        x, iters = lm.solve_pcg(A, M, b, max_iter=200)
        assert rel(M.solve(b)) > 0.5  # the preconditioner alone misses most of the step
        assert rel(x) < 1e-3  # the accuracy a condition number near 1e13 allows
        assert 0 < iters < 100
    # with an exact factorization CG stops at once
    x0, it0 = lm.solve_pcg(A, SpdFactorizer(backend=backend).factor_scaled(H, S, 0.0), b)
    assert it0 <= 3 and rel(x0) < 1e-3


def test_marginal_covariance_is_inverse_schur_complement() -> None:
    H = _random_spd(120, 3).toarray()
    sel = np.array([10, 119, 40])
    rest = np.setdiff1d(np.arange(120), sel)
    S = H[np.ix_(sel, sel)] - H[np.ix_(sel, rest)] @ np.linalg.solve(H[np.ix_(rest, rest)], H[np.ix_(rest, sel)])
    C = cov_mod.marginal_covariance(sp.csc_matrix(H), sel)
    assert np.allclose(C, np.linalg.inv(S), rtol=1e-8)


class _RotationSamples:
    """r = Log(R_k^T R(t_k)) / sigma: fitting a rotation spline (a nonlinear manifold problem)."""

    dim = 3
    loss = None
    name = "rot"

    def __init__(self, model: TrajectoryModel, t: np.ndarray, R: np.ndarray, sigma: float) -> None:
        self.model, self.t, self.R, self.sigma = model, t, R, sigma

    def linearize(self, params, jacobians):
        ev = self.model.rotation(params).evaluate(self.t, derivatives=0, jacobians=jacobians)
        e = so3.log(np.swapaxes(self.R, 1, 2) @ ev.R)
        blocks = []
        if jacobians:
            Ji = so3.right_jacobian_inv(e) / self.sigma
            vals = np.concatenate([Ji @ ev.J_R[:, l] for l in range(3)], axis=2)
            blocks.append(JacobianBlock(ROTATION, spline_columns(ev.start, 3), vals))
        return Linearization(e / self.sigma, blocks)


def test_lm_fits_rotation_spline_from_far_start_monotonic_history() -> None:
    grid = KnotGrid(0.0, 0.1, 20)
    model = TrajectoryModel(0, grid, grid)
    t = np.linspace(0.0, 2.0, 200)
    R_true = so3.exp(np.stack([0.3 * np.sin(t), 0.5 * t, 0.2 * np.cos(2 * t)], axis=1))
    prob = Problem()
    m = grid.n_control(3)
    start = np.broadcast_to(so3.exp(np.array([0.4, -0.3, 0.2])), (m, 3, 3)).copy()  # 30 deg off
    prob.add_parameter(ParameterBlock(ROTATION, start, manifold="so3", time_key=np.repeat(grid.control_times(3), 3)))
    prob.add_residual(_RotationSamples(model, t, R_true, 1e-3))
    res = lm.solve(prob, lm.LmOptions(max_iterations=30, tolerance=1e-12))
    costs = [h["cost"] for h in res.history]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    err = so3.log(np.swapaxes(R_true, 1, 2) @ So3Spline(grid, prob.params[ROTATION].value).evaluate(t, derivatives=0).R)
    assert np.abs(err).max() < 2e-3  # the spline's approximation error at 10 Hz knots
    assert res.history[-1]["cost"] < 1e-3 * res.initial_cost
    for h in res.history[1:]:
        assert {"cost", "lambda", "step_norm", "time_s"} <= set(h)


class _LineFit:
    """y = a + b x with whitened residuals; a robust loss on each point."""

    dim = 1
    name = "line"

    def __init__(self, x: np.ndarray, y: np.ndarray, loss: RobustLoss | None) -> None:
        self.x, self.y, self.loss = x, y, loss

    def linearize(self, params, jacobians):
        a, b = params["ab"].value
        r = ((a + b * self.x) - self.y)[:, None] / 0.01
        blocks = []
        if jacobians:
            n = self.x.shape[0]
            vals = np.stack([np.ones(n), self.x], axis=1)[:, None, :] / 0.01
            blocks.append(JacobianBlock("ab", np.broadcast_to(np.arange(2), (n, 2)), vals))
        return Linearization(r, blocks)


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_robust_loss_irls_rejects_outliers(kind: str) -> None:
    rng = np.random.default_rng(4)
    x = np.linspace(0, 10, 200)
    y = 1.0 + 0.5 * x + 0.01 * rng.normal(size=200)
    y[::25] += 2.0  # 8 gross outliers (200 sigma)
    est = {}
    for loss in (None, RobustLoss(kind, 3.0)):
        prob = Problem()
        prob.add_parameter(ParameterBlock("ab", np.zeros(2)))
        prob.add_residual(_LineFit(x, y, loss))
        lm.solve(prob, lm.LmOptions(max_iterations=50, tolerance=1e-12))
        est[loss is None] = prob.params["ab"].value
    assert np.abs(est[False] - [1.0, 0.5]).max() < 5e-3  # robust
    assert np.abs(est[True] - [1.0, 0.5]).max() > 2e-2  # plain least squares is pulled away


def test_prior_only_problem_covariance_equals_prior() -> None:
    prob = Problem()
    prob.add_parameter(ParameterBlock("x", np.zeros(3)))
    prob.add_residual(PriorResidual("p", "x", np.arange(3), np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3])))
    res = lm.solve(prob)
    assert np.allclose(prob.params["x"].value, [1, 2, 3])
    C = cov_mod.marginal_covariance(res.H, prob.columns("x"))
    assert np.allclose(np.sqrt(np.diag(C)), [0.1, 0.2, 0.3])


def test_remaining_decrease_extrapolates_only_a_clearly_contracting_sequence() -> None:
    assert lm.remaining_decrease(2.0, 0.076) == pytest.approx(0.076 * 0.038 / 0.962)
    assert lm.remaining_decrease(1.0, 0.6) == np.inf  # slow tail: no extrapolation
    assert lm.remaining_decrease(np.inf, 2.0) == np.inf  # no previous step near the minimum
    assert lm.remaining_decrease(0.0, 0.0) == np.inf
    # a geometric sequence: the extrapolation is its exact remainder
    q = 0.1
    d = 3.0 * q ** np.arange(40)
    assert lm.remaining_decrease(d[4], d[5]) == pytest.approx(d[6:].sum(), rel=1e-9)


def test_lm_reusing_the_factor_near_the_minimum_reaches_the_same_solution() -> None:
    # a Cauchy loss converges linearly under IRLS steps (no radial curvature): many iterations near the minimum
    rng = np.random.default_rng(4)
    x = np.linspace(0, 10, 200)
    y = 1.0 + 0.5 * x + 0.01 * rng.normal(size=200)
    y[::25] += 0.05
    out = {}
    for reuse in (False, True):
        prob = Problem()
        prob.add_parameter(ParameterBlock("ab", np.zeros(2)))
        prob.add_residual(_LineFit(x, y, RobustLoss("cauchy", 1.0)))
        res = lm.solve(prob, lm.LmOptions(max_iterations=50, tolerance=1e-14, min_decrease=0.0, reuse_factor=reuse,
                                          robust_curvature=False,
                                          reuse_factor_below=0.5))
        out[reuse] = (prob.params["ab"].value.copy(), res)
    (ab0, res0), (ab1, res1) = out[False], out[True]
    assert not any(h.get("reused_factor") for h in res0.history[1:])
    assert sum(bool(h.get("reused_factor")) for h in res1.history[1:]) >= 5  # the path under test was taken
    assert all(h["cg_iterations"] <= 10 for h in res1.history[1:])
    assert res1.cost == pytest.approx(res0.cost, rel=1e-12)
    assert np.allclose(ab1, ab0, rtol=0, atol=1e-9)
    # the last steps reused the factor: the information matrix returned is the one that factor belongs
    # to (a few IRLS steps before the final point: within 2 % here), with the factor itself
    assert res1.history[-1]["reused_factor"]
    assert res1.H is not None and np.allclose(res1.H.toarray(), res0.H.toarray(), rtol=0.02)
    S = lm.jacobi_scale(res1.H)
    b = np.array([1.0, -2.0])
    assert np.allclose(res1.factor.solve(S * (res1.H @ (S * b))), b, rtol=1e-9)
    exact = lm.solve(prob, lm.LmOptions(max_iterations=50, tolerance=1e-14, min_decrease=0.0, reuse_factor=True,
                                        robust_curvature=False,
                                        reuse_factor_below=0.5, exact_final_information=True))
    assert exact.H is not None and np.allclose(exact.H.toarray(), res0.H.toarray(), rtol=1e-6)


def test_a_linear_problem_stops_after_its_exact_step_and_irls_does_not() -> None:
    assert lm.model_error_decrease(1.015, 0.095, 1e-6) == pytest.approx(0.015 * 0.095 + 1e-6 * 0.095)
    rng = np.random.default_rng(5)
    x = np.linspace(0, 10, 200)
    y = 1.0 + 0.5 * x + 0.01 * rng.normal(size=200)
    prob = Problem()
    prob.add_parameter(ParameterBlock("ab", np.array([1.003, 0.499])))
    prob.add_residual(_LineFit(x, y, None))
    res = lm.solve(prob, lm.LmOptions(max_iterations=50))
    # least squares on a line: the first step is exact (gain ratio 1), nothing is left to decrease
    # (from far away rounding, 1e-16 of a large decrease, would keep it going: the bound is cautious)
    assert res.reason == "quadratic_model_exact" and res.iterations == 1
    assert res.history[1]["gain_ratio"] == pytest.approx(1.0, abs=1e-9)
    y[::25] += 2.0  # outliers under a Huber loss: the reweighting makes the model inexact, LM goes on
    prob = Problem()
    prob.add_parameter(ParameterBlock("ab", np.zeros(2)))
    prob.add_residual(_LineFit(x, y, RobustLoss("huber", 3.0)))
    res = lm.solve(prob, lm.LmOptions(max_iterations=50, tolerance=1e-9))
    assert res.iterations > 2 and np.abs(prob.params["ab"].value - [1.0, 0.5]).max() < 5e-3
