"""B-spline bases, R^d spline derivatives and the cumulative SO(3) spline: values, time
derivatives and Jacobians against central differences over the whole time range."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.errors import EstimationError
from kls_fusion.estimation.residuals.numdiff import numerical_jacobian, so3_local, so3_retract
from kls_fusion.estimation.spline.bspline import (
    KnotGrid,
    RdSpline,
    basis_matrix,
    basis_weights,
    cumulative_basis_matrix,
)
from kls_fusion.estimation.spline.so3_spline import So3Spline, fit_control_rotations
from kls_fusion.geometry import so3

M4 = np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]]) / 6.0
M4c = np.array([[6, 5, 1, 0], [0, 3, 3, 0], [0, -3, 3, 0], [0, 1, -2, 1]]) / 6.0
M3 = np.array([[1, 1, 0], [-2, 2, 0], [1, -2, 1]]) / 2.0
M3c = np.array([[2, 1, 0], [0, 2, 0], [0, -1, 1]]) / 2.0


def test_basis_matrices_match_math_md() -> None:
    assert np.allclose(basis_matrix(4), M4)
    assert np.allclose(cumulative_basis_matrix(4), M4c)
    assert np.allclose(basis_matrix(3), M3)
    assert np.allclose(cumulative_basis_matrix(3), M3c)


@settings(max_examples=50, deadline=None)
@given(st.integers(2, 6), st.floats(0.0, 1.0))
def test_basis_partition_of_unity_and_cumulative_start(order: int, u: float) -> None:
    w = basis_weights(np.array([u]), order)[0]
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.all(w >= -1e-12)
    wc = basis_weights(np.array([u]), order, cumulative=True)[0]
    assert wc[0] == pytest.approx(1.0, abs=1e-12)
    # derivatives of the weights sum to zero (a constant spline has zero velocity)
    assert basis_weights(np.array([u]), order, 1, 0.3).sum() == pytest.approx(0.0, abs=1e-10)


def _times(grid: KnotGrid, n: int = 37, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(grid.t0_s + 1e-4, grid.t_end_s - 1e-4, n))
    # keep clear of knots, where the highest derivative jumps
    s = (t - grid.t0_s) / grid.dt_s
    frac = s - np.floor(s)
    t[frac < 1e-3] += 2e-3 * grid.dt_s
    t[frac > 1 - 1e-3] -= 2e-3 * grid.dt_s
    return t


@pytest.mark.parametrize("order", [2, 3, 4, 5])
def test_rd_spline_time_derivatives_match_differences(order: int) -> None:
    grid = KnotGrid(-0.3, 0.05, 20)
    rng = np.random.default_rng(order)
    spl = RdSpline(grid, rng.normal(size=(grid.n_control(order), 3)), order)
    t = _times(grid)
    h = 1e-6
    for r in range(1, order - 1 + 1):
        analytic = spl.evaluate(t, r)
        numeric = (spl.evaluate(t + h, r - 1) - spl.evaluate(t - h, r - 1)) / (2 * h)
        scale = 1.0 + np.abs(analytic).max()
        assert np.abs(analytic - numeric).max() / scale < 1e-6, r
    start, ws, vals = spl.evaluate_all(t, order - 1)
    assert np.allclose(vals[1], spl.evaluate(t, 1))


@pytest.mark.parametrize("order", [2, 4])
def test_rd_spline_jacobian_is_the_weights(order: int) -> None:
    grid = KnotGrid(0.0, 0.1, 6)
    rng = np.random.default_rng(1)
    ctrl = rng.normal(size=(grid.n_control(order), 2))
    t = _times(grid, 9)
    for r in range(order):
        start, w = RdSpline(grid, ctrl, order).weights(t, r)
        J = numerical_jacobian(lambda c: RdSpline(grid, c, order).evaluate(t, r), ctrl)
        J = J.reshape(len(t), 2, -1, 2)  # (n, d, m, d)
        dense = np.zeros((len(t), ctrl.shape[0]))
        for n in range(len(t)):
            dense[n, start[n] : start[n] + order] = w[n]
        assert np.allclose(J[:, 0, :, 0], dense, atol=1e-6 * (1 + np.abs(dense).max()))
        assert np.allclose(J[:, 0, :, 1], 0.0, atol=1e-9)


def _rotation_spline(order: int, seed: int, dt: float = 0.05, n_seg: int = 14, step: float = 0.4) -> So3Spline:
    rng = np.random.default_rng(seed)
    grid = KnotGrid(0.2, dt, n_seg)
    m = grid.n_control(order)
    R = [so3.exp(rng.normal(size=3))]
    for _ in range(m - 1):
        R.append(R[-1] @ so3.exp(step * rng.normal(size=3)))
    return So3Spline(grid, np.array(R), order)


@pytest.mark.parametrize("order", [2, 3, 4])
def test_so3_spline_interpolates_cumulative_definition(order: int) -> None:
    spl = _rotation_spline(order, 3)
    t = _times(spl.grid, 11)
    ev = spl.evaluate(t, derivatives=0)
    i, u = spl.grid.locate(t)
    Bc = basis_weights(u, order, cumulative=True)
    for n in range(len(t)):
        R = spl.R_ctrl[i[n]].copy()
        for j in range(1, order):
            d = so3.log(spl.R_ctrl[i[n] + j - 1].T @ spl.R_ctrl[i[n] + j])
            R = R @ so3.exp(Bc[n, j] * d)
        assert np.allclose(ev.R[n], R, atol=1e-12)
    assert np.allclose(np.swapaxes(ev.R, 1, 2) @ ev.R, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("order", [2, 3, 4])
@pytest.mark.parametrize("dt,step", [(0.05, 0.4), (0.0025, 0.0065)])
def test_so3_spline_angular_velocity_and_acceleration(order: int, dt: float, step: float) -> None:
    spl = _rotation_spline(order, 5, dt=dt, step=step)
    t = _times(spl.grid, 41)
    ev = spl.evaluate(t, derivatives=2)
    h = 1e-4 * dt
    Rp = spl.evaluate(t + h, derivatives=0).R
    Rm = spl.evaluate(t - h, derivatives=0).R
    omega_num = so3.log(np.swapaxes(Rm, 1, 2) @ Rp) / (2 * h)
    scale = np.abs(ev.omega).max()
    assert np.abs(ev.omega - omega_num).max() < 1e-6 * scale
    if order >= 3:
        alpha_num = (spl.evaluate(t + h).omega - spl.evaluate(t - h).omega) / (2 * h)
        scale = np.abs(ev.alpha).max()
        assert np.abs(ev.alpha - alpha_num).max() < 1e-5 * scale


@pytest.mark.parametrize("order", [2, 3, 4])
@pytest.mark.parametrize("dt,step", [(0.05, 0.5), (0.0025, 0.0065)])
def test_so3_spline_jacobians_against_retract(order: int, dt: float, step: float) -> None:
    spl = _rotation_spline(order, 7, dt=dt, step=step, n_seg=6)
    t = _times(spl.grid, 13)
    ev = spl.evaluate(t, jacobians=True)
    m = spl.R_ctrl.shape[0]
    J_R = numerical_jacobian(
        lambda R: So3Spline(spl.grid, R, order).evaluate(t, derivatives=0).R,
        spl.R_ctrl, retract=so3_retract, local=lambda a, b: so3_local(a, b),
    ).reshape(len(t), 3, m, 3)
    J_w = numerical_jacobian(
        lambda R: So3Spline(spl.grid, R, order).evaluate(t).omega, spl.R_ctrl, retract=so3_retract
    ).reshape(len(t), 3, m, 3)
    for n in range(len(t)):
        dense_R = np.zeros((3, m, 3))
        dense_w = np.zeros((3, m, 3))
        for l in range(order):
            dense_R[:, ev.start[n] + l] = ev.J_R[n, l]
            dense_w[:, ev.start[n] + l] = ev.J_omega[n, l]
        assert np.abs(J_R[n] - dense_R).max() < 1e-6
        assert np.abs(J_w[n] - dense_w).max() < 1e-6 * (1 + np.abs(dense_w).max())


def test_locate_rejects_times_far_outside() -> None:
    grid = KnotGrid(0.0, 0.1, 5)
    with pytest.raises(EstimationError, match="outside its range"):
        grid.locate(np.array([0.9]))
    i, u = grid.locate(np.array([0.5, -0.05]))
    assert i.tolist() == [4, 0] and u[0] == pytest.approx(1.0) and u[1] == pytest.approx(-0.5)


def test_fit_control_rotations_reproduces_slow_rotation() -> None:
    grid = KnotGrid(0.0, 0.01, 100)
    t = np.linspace(-0.05, 1.05, 500)
    R = so3.exp(np.outer(t, [0.0, 0.0, 2.0]))
    ctrl = fit_control_rotations(grid, t, R, 3)
    spl = So3Spline(grid, ctrl, 3)
    tt = np.linspace(0.0, 0.99, 50)
    err = so3.log(np.swapaxes(spl.evaluate(tt).R, 1, 2) @ so3.exp(np.outer(tt, [0, 0, 2.0])))
    assert np.abs(err).max() < 1e-9
    assert np.allclose(spl.evaluate(tt).omega, [0, 0, 2.0], atol=1e-9)
