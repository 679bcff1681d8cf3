"""A random spline trajectory with a turning head, a scanner mount and plane rows (scanner-frame
features with object planes) for the Jacobian tests of the step-6 residual blocks; ``check_jacobians``
compares a block's analytic Jacobians with central differences through retract."""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.estimation.residuals.plane_block import BORESIGHT, L_SCANNER, PLANES
from kls_fusion.estimation.residuals.plane_residuals import PlaneRows
from kls_fusion.estimation.solver.problem import ParameterBlock
from kls_fusion.estimation.spline.bias_model import bias_grid
from kls_fusion.estimation.spline.bspline import KnotGrid
from kls_fusion.estimation.spline.trajectory import IMU_DELAY, POSITION, POSITION_ORDER, ROTATION, ROTATION_ORDER, TrajectoryModel
from kls_fusion.geometry import so3
from kls_fusion.lidar.correspondences import in_plane_axes

T_REF = 1_700_000_000_000_000_000


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def model_params(seed: int, time_base: str, dt: float = 0.02, n_seg: int = 14):  # type: ignore[no-untyped-def]
    """A random trajectory (head turning ~2.6 rad/s), mount and three planes."""
    rng = np.random.default_rng(seed)
    grid = KnotGrid(-0.05, dt, n_seg)
    model = TrajectoryModel(T_REF, grid, bias_grid(grid.t0_s, grid.t_end_s, 0.1), time_base)
    tp = grid.control_times(POSITION_ORDER)
    ctrl_p = np.column_stack([6 * tp, 1.5 * np.sin(2 * tp), 0.2 * tp**2]) + 0.01 * rng.normal(size=(len(tp), 3))
    R = [so3.exp(rng.normal(size=3))]
    for _ in range(grid.n_control(ROTATION_ORDER) - 1):
        R.append(R[-1] @ so3.exp(np.array([0.003, -0.002, 2.6 * dt]) + 0.005 * rng.normal(size=3)))
    params = {
        POSITION: ParameterBlock(POSITION, ctrl_p),
        ROTATION: ParameterBlock(ROTATION, np.array(R), manifold="so3"),
        IMU_DELAY: ParameterBlock(IMU_DELAY, np.array([0.0023])),
        L_SCANNER: ParameterBlock(L_SCANNER, np.array([0.04, -0.02, 0.15])),
        BORESIGHT: ParameterBlock(BORESIGHT, so3.exp(np.array([0.01, -0.02, 0.3]))[None], manifold="so3"),
        PLANES: ParameterBlock(PLANES, rng.normal(size=(3, 3)) * [0.03, 0.01, 0.01]),
    }
    return model, params


def plane_rows(model: TrajectoryModel, K: int, seed: int) -> PlaneRows:
    rng = np.random.default_rng(seed)
    g = model.grid
    t = np.sort(rng.uniform(g.t0_s + 0.03, g.t_end_s - 0.03, K))
    s = (t - g.t0_s) / g.dt_s
    frac = s - np.floor(s)
    t = t + np.where((frac < 0.03) | (frac > 0.97), 0.06 * g.dt_s, 0.0)  # keep clear of knots
    n0 = _unit(rng.normal(size=(3, 3)))
    k1, k2 = in_plane_axes(n0)
    plane = rng.integers(0, 3, K)
    e1 = _unit(rng.normal(size=(K, 3)))
    ns = _unit(rng.normal(size=(K, 3)))
    e1 = _unit(e1 - np.einsum("ij,ij->i", e1, ns)[:, None] * ns)
    e2 = np.cross(ns, e1)
    cov = 1e-6 * (e1[:, :, None] * e1[:, None, :] + 2 * e2[:, :, None] * e2[:, None, :])
    return PlaneRows(
        t_ns=T_REF + np.round(t * 1e9).astype(np.int64),
        c_scanner=rng.normal(size=(K, 3)) * 6.0,
        n_scanner=ns,
        sigma_d=rng.uniform(1e-3, 3e-3, K),
        cov_n_scanner=cov,
        feature=np.arange(K),
        plane=plane,
        c0=rng.normal(size=(3, 3))[plane] * 5.0,
        n0=n0[plane],
        k1_0=k1[plane],
        k2_0=k2[plane],
    )


def _dense(lin, params, n: int, dim: int) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    out: dict[str, np.ndarray] = {}
    for jb in lin.blocks:
        D = out.setdefault(jb.param, np.zeros((n * dim, params[jb.param].tangent_size)))
        rows = np.arange(n)[:, None] * dim + jb.row_offset + np.arange(jb.vals.shape[1])[None, :]
        for w in range(jb.cols.shape[1]):
            np.add.at(D, (rows, np.broadcast_to(jb.cols[:, w : w + 1], rows.shape)), jb.vals[:, :, w])
    return out


def check_jacobians(block, params, names, tol: float = 1e-6) -> None:  # type: ignore[no-untyped-def]
    lin = block.linearize(params, True)
    n, dim = lin.r.shape
    dense = _dense(lin, params, n, dim)
    for name in names:
        blk = params[name]

        def fun(value, name=name, blk=blk):  # type: ignore[no-untyped-def]
            p = dict(params)
            p[name] = ParameterBlock(name, value, blk.manifold)
            return block.linearize(p, False).r.reshape(-1)

        if blk.manifold == "so3":
            def retract(R, dx):  # type: ignore[no-untyped-def]
                return R @ so3.exp(dx.reshape(-1, 3))
        else:
            def retract(x, dx):  # type: ignore[no-untyped-def]
                return x + dx.reshape(x.shape)
        eps = 1e-7 if name == IMU_DELAY else 1e-6
        num = numerical_jacobian(fun, blk.value, retract=retract, dim=blk.tangent_size, eps=eps)
        ana = dense.get(name, np.zeros_like(num))
        err = np.abs(num - ana).max() / (1.0 + np.abs(num).max())
        assert err < tol, f"d r_plane / d {name}: relative error {err:.2e}"
        assert np.abs(num).max() > 0, f"{name}: no sensitivity at all (test data degenerate)"
