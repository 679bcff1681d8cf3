"""The robust losses' radial curvature (Newton steps while LM reuses its factor): the operator is the
Hessian of the robust cost, and the solve reaches the IRLS solution in fewer iterations."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.solver import lm
from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, Problem, RobustLoss


class _Points3:
    """3-D observations of a point moving linearly: r_i = (p + t_i v - y_i) / sigma, one robust loss per
    3-vector (the loss acts on its norm, as for the GNSS and plane rows)."""

    dim = 3
    name = "points"

    def __init__(self, t: np.ndarray, y: np.ndarray, loss: RobustLoss | None, sigma: float = 0.01) -> None:
        self.t, self.y, self.loss, self.sigma = t, y, loss, sigma

    def linearize(self, params, jacobians):
        p, v = params["pv"].value[:3], params["pv"].value[3:]
        r = (p + self.t[:, None] * v - self.y) / self.sigma
        blocks = []
        if jacobians:
            n = self.t.shape[0]
            vals = np.zeros((n, 3, 6))
            vals[:, :, :3] = np.eye(3) / self.sigma
            vals[:, :, 3:] = np.eye(3) * self.t[:, None, None] / self.sigma
            blocks.append(JacobianBlock("pv", np.broadcast_to(np.arange(6), (n, 6)), vals))
        return Linearization(r, blocks)


def _data(seed: int, outlier: float) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 5.0, 120)
    y = np.array([1.0, -2.0, 0.5]) + t[:, None] * np.array([0.3, 0.1, -0.2]) + 0.01 * rng.normal(size=(120, 3))
    y[::10] += outlier * rng.normal(size=(12, 3))
    return t, y


def _problem(t: np.ndarray, y: np.ndarray, loss: RobustLoss | None, x0: np.ndarray) -> Problem:
    prob = Problem()
    prob.add_parameter(ParameterBlock("pv", x0.copy()))
    prob.add_residual(_Points3(t, y, loss))
    return prob


def _cost_gradient(prob: Problem, x: np.ndarray) -> np.ndarray:
    params = {"pv": ParameterBlock("pv", x)}
    ev = prob.evaluate(jacobians=True, params=params)
    J, r = prob.assemble(ev)
    out: np.ndarray = J.T @ r
    return out


@pytest.mark.parametrize("kind", ["huber", "cauchy"])
def test_radial_curvature_operator_is_the_hessian_of_the_robust_cost(kind: str) -> None:
    t, y = _data(1, 0.05)
    x = np.array([1.001, -1.998, 0.503, 0.299, 0.101, -0.2])
    prob = _problem(t, y, RobustLoss(kind, 3.0), x)
    ev = prob.evaluate(jacobians=True)
    curv = prob.radial_curvature(ev, floor=-np.inf)  # unclipped: the exact Hessian
    assert curv is not None
    J, r = prob.assemble(ev)
    g = J.T @ r
    # the gradient of the robust cost is J^T r of the IRLS rows (central differences of the cost)
    h = 1e-7
    num_g = np.array([(prob.evaluate(params={"pv": ParameterBlock("pv", x + h * e)}).cost
                       - prob.evaluate(params={"pv": ParameterBlock("pv", x - h * e)}).cost) / (2 * h)
                      for e in np.eye(6)])
    assert np.allclose(g, num_g, rtol=1e-5, atol=1e-3)
    H_newton = np.stack([J.T @ curv.apply(J @ e) for e in np.eye(6)], axis=1)
    H_num = np.stack([(_cost_gradient(prob, x + h * e) - _cost_gradient(prob, x - h * e)) / (2 * h)
                      for e in np.eye(6)], axis=1)
    assert np.allclose(H_newton, H_num, rtol=1e-4, atol=1e-2 * np.abs(H_num).max() * 1e-3)
    H_irls = (J.T @ J).toarray()
    assert not np.allclose(H_irls, H_num, rtol=1e-3)  # the IRLS matrix is not the Hessian here


def test_radial_factor_clips_the_negative_curvature_beyond_the_threshold() -> None:
    e = np.array([0.0, 1.0, 3.0, 6.0])
    assert np.allclose(RobustLoss("cauchy", 3.0).radial_factor(e, 0.1), [1.0, 0.8, 0.1, 0.1])
    assert np.allclose(RobustLoss("huber", 3.0).radial_factor(e, 0.1), [1.0, 1.0, 1.0, 0.1])
    assert np.allclose(RobustLoss("none", 3.0).radial_factor(e, 0.1), 1.0)


def test_newton_steps_reach_the_irls_solution_in_fewer_iterations() -> None:
    t, y = _data(2, 0.06)
    x0 = np.array([1.0, -2.0, 0.5, 0.3, 0.1, -0.2])
    out = {}
    for curvature in (False, True):
        prob = _problem(t, y, RobustLoss("cauchy", 3.0), x0)
        res = lm.solve(prob, lm.LmOptions(max_iterations=60, tolerance=1e-13, min_decrease=0.0, reuse_factor=True,
                                          reuse_factor_below=0.5, robust_curvature=curvature))
        out[curvature] = (prob.params["pv"].value.copy(), res)
    (x_irls, r_irls), (x_newton, r_newton) = out[False], out[True]
    assert r_irls.converged and r_newton.converged
    assert sum(bool(h.get("reused_factor")) for h in r_newton.history[1:]) >= 1  # the path under test
    assert r_newton.cost == pytest.approx(r_irls.cost, rel=1e-10)
    assert np.allclose(x_newton, x_irls, rtol=0, atol=1e-7)
    assert r_newton.iterations < r_irls.iterations
    # the information matrix returned is still the IRLS one (J^T W J of a factorized iteration)
    assert r_newton.H is not None and r_irls.H is not None
    assert np.allclose(r_newton.H.toarray(), r_irls.H.toarray(), rtol=0.05)
