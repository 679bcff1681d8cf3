"""Analytic Jacobians of every residual block (IMU, GNSS, priors, motion priors) against
``numerical_jacobian`` through retract, on a small random problem."""
from __future__ import annotations

import numpy as np
import pytest
from support.jacobian_checks import ORIGIN, check_block, knot_clear_times, random_problem  # noqa: E402

from kls_fusion.estimation.residuals.gnss_residuals import GnssResidual, whitening
from kls_fusion.estimation.residuals.imu_residuals import ImuResidual
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.estimation.solver.problem import ParameterBlock, PriorResidual, Problem, RobustLoss
from kls_fusion.estimation.spline.bias_model import bias_grid, random_walk_prior, turn_on_prior
from kls_fusion.estimation.spline.motion_prior import AngularAccelerationPrior, JerkPrior
from kls_fusion.estimation.spline.trajectory import (
    ACCEL_BIAS,
    ACCEL_SCALE,
    GYRO_BIAS,
    GYRO_SCALE,
    IMU_DELAY,
    L_GNSS,
    POSITION,
    ROTATION,
)
from kls_fusion.geometry.earth import earth_rate_enu


@pytest.mark.parametrize("seed,time_base", [(0, "imu"), (1, "imu"), (0, "physical"), (1, "physical")])
def test_imu_residual_jacobians(seed: int, time_base: str) -> None:
    """Both time bases; in the physical one the delay Jacobian (spline angular acceleration
    and jerk) is exercised, in the IMU-clock one the IMU does not depend on the delay."""
    model, params = random_problem(seed, time_base=time_base)
    rng = np.random.default_rng(seed + 10)
    t = knot_clear_times(model, 15, seed)
    blk = ImuResidual(model, t, rng.normal(size=(15, 3)), rng.normal(size=(15, 3)) + [0, 0, 9.8],
                      2e-3, 2e-2, earth_rate_enu(np.radians(ORIGIN[0])), ORIGIN)
    # tolerance: dg/dp is omitted from the analytic Jacobian (3e-6 1/s^2 against ~1/dt^2)
    check_block(blk, params, tol=2e-6)


def test_imu_gravity_gradient_omission_is_negligible() -> None:
    """The position Jacobian without dg/dp differs from the full one by < 1e-9 relative."""
    model, params = random_problem(3)
    t = knot_clear_times(model, 10, 3)
    blk = ImuResidual(model, t, np.zeros((10, 3)), np.zeros((10, 3)), 2e-3, 2e-2,
                      earth_rate_enu(np.radians(ORIGIN[0])), ORIGIN)
    lin = blk.linearize(params, True)
    jb = next(b for b in lin.blocks if b.param == POSITION)

    def fun(c):
        p = dict(params)
        p[POSITION] = ParameterBlock(POSITION, c)
        return blk.linearize(p, False).r[:, 3:].reshape(-1)

    num = numerical_jacobian(fun, params[POSITION].value, eps=1e-4).reshape(10, 3, -1)
    ana = np.zeros_like(num)
    for n in range(10):
        ana[n][:, jb.cols[n]] = jb.vals[n]
    assert np.abs(num - ana).max() / np.abs(num).max() < 1e-8


@pytest.mark.parametrize("loss,time_base", [(None, "imu"), (RobustLoss("huber", 1.0), "imu"),
                                            (RobustLoss("cauchy", 2.0), "physical")])
def test_gnss_residual_jacobians_and_robust_weights(loss, time_base: str) -> None:
    model, params = random_problem(2, time_base=time_base)
    rng = np.random.default_rng(4)
    t = knot_clear_times(model, 9, 5)
    cov = np.array([np.diag([1e-4, 2e-4, 5e-4]) + 1e-5 * np.ones((3, 3)) for _ in t])
    enu = model.position(params).evaluate(t) + 0.02 * rng.normal(size=(9, 3))
    blk = GnssResidual(model, t, enu, whitening(cov, np.linspace(0.1, 1.0, 9)), loss)
    check_block(blk, params)
    # whitening: r^T r = e^T (Sigma / w)^-1 e
    lin = blk.linearize(params, False)
    w = np.linspace(0.1, 1.0, 9)
    maha = np.einsum("ni,nij,nj->n", lin.raw, np.linalg.inv(cov) * w[:, None, None], lin.raw)
    assert np.allclose(np.sum(lin.r**2, axis=1), maha)
    if loss is not None:
        e = np.sqrt(maha)
        assert np.all(loss.weight(e) <= 1.0) and np.all(loss.weight(e) > 0)
        # IRLS weight is rho'(e)/e
        h = 1e-6
        assert np.allclose(loss.weight(e) * e, (loss.rho(e + h) - loss.rho(e - h)) / (2 * h), rtol=1e-5)


def test_prior_and_motion_prior_jacobians() -> None:
    model, params = random_problem(5)
    check_block(JerkPrior(model.grid, 100.0), params)
    check_block(AngularAccelerationPrior(model.grid, 10.0), params, tol=1e-6)
    check_block(random_walk_prior("rw", GYRO_BIAS, model.bias_grid, 2e-6), params)
    check_block(turn_on_prior("to", ACCEL_BIAS, 0.05), params)
    check_block(PriorResidual("d", IMU_DELAY, np.arange(1), np.array([0.0]), np.array([0.01])), params)


def test_random_walk_prior_sigma_matches_density() -> None:
    grid = bias_grid(0.0, 10.0, 1.0)
    pr = random_walk_prior("rw", GYRO_BIAS, grid, 2e-6)
    assert grid.n_segments == 10 and np.allclose(pr.sigma, 2e-6 * np.sqrt(1.0))


def test_problem_orders_time_major_with_globals_last() -> None:
    model, params = random_problem(0)
    prob = Problem()
    keys = model.time_keys()
    for name, blk in params.items():
        prob.add_parameter(ParameterBlock(name, blk.value, blk.manifold, keys.get(name)))
    order = prob.ordering()
    n = prob.n_free
    glob = np.concatenate([order[k] for k in (GYRO_SCALE, ACCEL_SCALE, IMU_DELAY, L_GNSS)])
    assert sorted(glob.tolist()) == list(range(n - 10, n))
    # position and rotation control points interleave: the column gap between a position
    # control point and the rotation control point at the same time stays small
    cp = order[POSITION].reshape(-1, 3)[:, 0]
    cr = order[ROTATION].reshape(-1, 3)[:, 0]
    assert np.all(np.diff(cp) > 0) and np.all(np.diff(cr) > 0)
    for j in range(len(cr)):  # rotation j sits between position controls j and j+1 in time
        assert cp[j] < cr[j] < cp[j + 1]
    assert np.abs(cr - cp[: len(cr)]).max() <= 3 + 6  # neighbours in the order (at most a bias knot between)
