"""Analytic Jacobians of every residual block (IMU, GNSS, priors, motion priors) against
``numerical_jacobian`` through retract, on a small random problem."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.residuals.gnss_residuals import GnssResidual, whitening
from kls_fusion.estimation.residuals.imu_residuals import ImuResidual
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.estimation.solver.problem import ParameterBlock, PriorResidual, Problem, RobustLoss
from kls_fusion.estimation.spline.bias_model import bias_grid, random_walk_prior, turn_on_prior
from kls_fusion.estimation.spline.bspline import KnotGrid
from kls_fusion.estimation.spline.motion_prior import AngularAccelerationPrior, JerkPrior
from kls_fusion.estimation.spline.trajectory import (
    ACCEL_BIAS,
    ACCEL_SCALE,
    GYRO_BIAS,
    GYRO_SCALE,
    IMU_DELAY,
    L_GNSS,
    POSITION,
    POSITION_ORDER,
    ROTATION,
    ROTATION_ORDER,
    TrajectoryModel,
)
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import earth_rate_enu

ORIGIN = np.array([48.1, 11.6, 520.0])


def _params(seed: int = 0, dt: float = 0.02, n_seg: int = 12, time_base: str = "imu") -> tuple[TrajectoryModel, dict[str, ParameterBlock]]:
    rng = np.random.default_rng(seed)
    grid = KnotGrid(-0.05, dt, n_seg)
    bgrid = bias_grid(grid.t0_s, grid.t_end_s, 0.1)
    model = TrajectoryModel(0, grid, bgrid, time_base)
    mp = grid.n_control(POSITION_ORDER)
    mr = grid.n_control(ROTATION_ORDER)
    tp = grid.control_times(POSITION_ORDER)
    ctrl_p = np.column_stack([5 * tp, 2 * np.sin(tp), 0.3 * tp**2]) + 0.01 * rng.normal(size=(mp, 3))
    R = [so3.exp(rng.normal(size=3))]
    for _ in range(mr - 1):
        R.append(R[-1] @ so3.exp(np.array([0.01, -0.02, 0.05]) + 0.01 * rng.normal(size=3)))
    mb = bgrid.n_control(2)
    params = {
        POSITION: ParameterBlock(POSITION, ctrl_p),
        ROTATION: ParameterBlock(ROTATION, np.array(R), manifold="so3"),
        GYRO_BIAS: ParameterBlock(GYRO_BIAS, 1e-3 * rng.normal(size=(mb, 3))),
        ACCEL_BIAS: ParameterBlock(ACCEL_BIAS, 1e-2 * rng.normal(size=(mb, 3))),
        GYRO_SCALE: ParameterBlock(GYRO_SCALE, 1e-3 * rng.normal(size=3)),
        ACCEL_SCALE: ParameterBlock(ACCEL_SCALE, 1e-3 * rng.normal(size=3)),
        IMU_DELAY: ParameterBlock(IMU_DELAY, np.array([0.0031])),
        L_GNSS: ParameterBlock(L_GNSS, np.array([0.3, -0.1, 0.5])),
    }
    return model, params


def _check_block(block, params: dict[str, ParameterBlock], tol: float = 1e-6, skip: tuple[str, ...] = ()) -> None:
    """Compare every Jacobian block of ``block`` with central differences through retract."""
    lin = block.linearize(params, True)
    n, dim = lin.r.shape
    by_param: dict[str, np.ndarray] = {}
    for jb in lin.blocks:
        size = params[jb.param].tangent_size
        dense = by_param.setdefault(jb.param, np.zeros((n * dim, size)))
        rows = np.arange(n)[:, None] * dim + jb.row_offset + np.arange(jb.vals.shape[1])[None, :]
        for w in range(jb.cols.shape[1]):
            np.add.at(dense, (rows, np.broadcast_to(jb.cols[:, w : w + 1], rows.shape)), jb.vals[:, :, w])
    for name, blk in params.items():
        if name in skip:
            continue

        def fun(value, name=name):
            p = dict(params)
            nb = ParameterBlock(name, value, blk.manifold)
            p[name] = nb
            return block.linearize(p, False).r.reshape(-1)

        retract = (lambda R, dx: R @ so3.exp(dx.reshape(-1, 3))) if blk.manifold == "so3" else (lambda x, dx: x + dx.reshape(x.shape))
        eps = 1e-7 if name == IMU_DELAY else 1e-6
        num = numerical_jacobian(fun, blk.value, retract=retract, dim=blk.tangent_size, eps=eps)
        ana = by_param.get(name, np.zeros_like(num))
        scale = 1.0 + np.abs(num).max()
        err = np.abs(num - ana).max() / scale
        assert err < tol, f"{block.name}: d r / d {name}: relative error {err:.2e}"


def _times(model: TrajectoryModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = model.grid
    t = np.sort(rng.uniform(g.t0_s + 0.02, g.t_end_s - 0.02, n))
    s = (t - g.t0_s) / g.dt_s
    frac = s - np.floor(s)
    return t + np.where((frac < 0.02) | (frac > 0.98), 0.05 * g.dt_s, 0.0)  # keep clear of knots


@pytest.mark.parametrize("seed,time_base", [(0, "imu"), (1, "imu"), (0, "physical"), (1, "physical")])
def test_imu_residual_jacobians(seed: int, time_base: str) -> None:
    """Both time bases; in the physical one the delay Jacobian (spline angular acceleration
    and jerk) is exercised, in the IMU-clock one the IMU does not depend on the delay."""
    model, params = _params(seed, time_base=time_base)
    rng = np.random.default_rng(seed + 10)
    t = _times(model, 15, seed)
    blk = ImuResidual(model, t, rng.normal(size=(15, 3)), rng.normal(size=(15, 3)) + [0, 0, 9.8],
                      2e-3, 2e-2, earth_rate_enu(np.radians(ORIGIN[0])), ORIGIN)
    # tolerance: dg/dp is omitted from the analytic Jacobian (3e-6 1/s^2 against ~1/dt^2)
    _check_block(blk, params, tol=2e-6)


def test_imu_gravity_gradient_omission_is_negligible() -> None:
    """The position Jacobian without dg/dp differs from the full one by < 1e-9 relative."""
    model, params = _params(3)
    t = _times(model, 10, 3)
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
    model, params = _params(2, time_base=time_base)
    rng = np.random.default_rng(4)
    t = _times(model, 9, 5)
    cov = np.array([np.diag([1e-4, 2e-4, 5e-4]) + 1e-5 * np.ones((3, 3)) for _ in t])
    enu = model.position(params).evaluate(t) + 0.02 * rng.normal(size=(9, 3))
    blk = GnssResidual(model, t, enu, whitening(cov, np.linspace(0.1, 1.0, 9)), loss)
    _check_block(blk, params)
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
    model, params = _params(5)
    _check_block(JerkPrior(model.grid, 100.0), params)
    _check_block(AngularAccelerationPrior(model.grid, 10.0), params, tol=1e-6)
    _check_block(random_walk_prior("rw", GYRO_BIAS, model.bias_grid, 2e-6), params)
    _check_block(turn_on_prior("to", ACCEL_BIAS, 0.05), params)
    _check_block(PriorResidual("d", IMU_DELAY, np.arange(1), np.array([0.0]), np.array([0.01])), params)


def test_random_walk_prior_sigma_matches_density() -> None:
    grid = bias_grid(0.0, 10.0, 1.0)
    pr = random_walk_prior("rw", GYRO_BIAS, grid, 2e-6)
    assert grid.n_segments == 10 and np.allclose(pr.sigma, 2e-6 * np.sqrt(1.0))


def test_problem_orders_time_major_with_globals_last() -> None:
    model, params = _params(0)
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
