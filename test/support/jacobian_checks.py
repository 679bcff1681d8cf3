"""Checks of residual blocks shared by the Jacobian tests: a random spline problem, the block's
analytic Jacobians against :func:`~kls_fusion.estimation.residuals.numdiff.numerical_jacobian`
through retract, and query times clear of the knots."""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.estimation.solver.problem import ParameterBlock
from kls_fusion.estimation.spline.bias_model import bias_grid
from kls_fusion.estimation.spline.bspline import KnotGrid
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

ORIGIN = np.array([48.1, 11.6, 520.0])


def random_problem(seed: int = 0, dt: float = 0.02, n_seg: int = 12, time_base: str = "imu") -> tuple[TrajectoryModel, dict[str, ParameterBlock]]:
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


def check_block(block, params: dict[str, ParameterBlock], tol: float = 1e-6, skip: tuple[str, ...] = ()) -> None:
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


def knot_clear_times(model: TrajectoryModel, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    g = model.grid
    t = np.sort(rng.uniform(g.t0_s + 0.02, g.t_end_s - 0.02, n))
    s = (t - g.t0_s) / g.dt_s
    frac = s - np.floor(s)
    return t + np.where((frac < 0.02) | (frac > 0.98), 0.05 * g.dt_s, 0.0)  # keep clear of knots
