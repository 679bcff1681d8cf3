"""Control residuals of step 6: the point-to-plane rows against fixed control surfaces and the 3-D rows
of target centres against control points, their Jacobians (spline control points, IMU delay, lever
arm, boresight, survey offsets) against central differences through retract, and zero residuals on
consistent data."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from support.step6_rows import check_jacobians as _check
from support.step6_rows import model_params as _model_params
from support.step6_rows import plane_rows as _rows

from kls_fusion.estimation.residuals.control_residuals import (
    CONTROL_PLANE_OFFSETS,
    CONTROL_POINT_OFFSETS,
    ControlPlaneBlock,
    ControlPointBlock,
    TargetObservations,
)
from kls_fusion.estimation.residuals.plane_block import BORESIGHT, L_SCANNER, PlaneBlock
from kls_fusion.estimation.solver.problem import ParameterBlock
from kls_fusion.estimation.spline.trajectory import IMU_DELAY, POSITION, ROTATION
from kls_fusion.geometry import so3


def _with_offsets(params, q: int, seed: int, name: str, shape):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    p = {k: v for k, v in params.items() if k != "planes"}
    p[name] = ParameterBlock(name, rng.normal(size=shape) * 0.003)
    return p


def _target_obs(model, params, k: int, seed: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    rows = _rows(model, k, seed)
    A = rng.normal(size=(k, 3, 3)) * 0.002
    return TargetObservations(np.arange(k) % 3, rows.t_ns, rows.c_scanner, A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(3),
                              np.full(k, 50, np.int64), np.full(k, 0.002))


@pytest.mark.parametrize("seed,time_base", [(0, "imu"), (2, "physical")])
def test_control_plane_block_jacobians_match_central_differences(seed: int, time_base: str) -> None:
    model, params = _model_params(seed, time_base)
    params = _with_offsets(params, 3, seed, CONTROL_PLANE_OFFSETS, (3,))
    block = ControlPlaneBlock(model, _rows(model, 25, seed + 10), None)
    _check(block, params, [POSITION, ROTATION, L_SCANNER, BORESIGHT, CONTROL_PLANE_OFFSETS])
    has_delay = any(jb.param == IMU_DELAY for jb in block.linearize(params, True).blocks)
    assert has_delay == (time_base == "imu")
    if has_delay:
        _check(block, params, [IMU_DELAY], tol=2e-6)


def test_control_plane_block_jacobians_with_sensitivity_terms() -> None:
    model, params = _model_params(3, "imu")
    params = _with_offsets(params, 3, 3, CONTROL_PLANE_OFFSETS, (3,))
    rows = _rows(model, 25, 13)
    rng = np.random.default_rng(14)
    K = len(rows)
    t = model.spline_time(model.seconds(rows.t_ns), params)
    R = model.rotation(params).evaluate(t, derivatives=0).R
    v = model.position(params).evaluate(t, 1)
    M, lever = PlaneBlock.mount(params)
    rows = dataclasses.replace(
        rows, sensitivity=rng.normal(size=(K, 6, 9)) * 0.3, M_extraction=so3.exp(rng.normal(size=(K, 3)) * 0.01) @ M,
        l_extraction=lever + rng.normal(size=(K, 3)) * 0.01, R_extraction=R @ so3.exp(rng.normal(size=(K, 3)) * 0.01),
        v_extraction=v + rng.normal(size=(K, 3)) * 0.05)
    block = ControlPlaneBlock(model, rows, None)
    _check(block, params, [POSITION, ROTATION, L_SCANNER, BORESIGHT, CONTROL_PLANE_OFFSETS])
    _check(block, params, [IMU_DELAY], tol=2e-6)


def test_control_plane_rows_vanish_on_the_true_surface_and_see_a_shift() -> None:
    """Features built from points on known surfaces give zero residuals (offsets zero); moving the
    trajectory 2 cm along a surface's normal moves its rows by 2 cm / sigma_d."""
    model, params = _model_params(4, "imu")
    params = _with_offsets(params, 3, 4, CONTROL_PLANE_OFFSETS, (3,))
    params[CONTROL_PLANE_OFFSETS].value[:] = 0.0
    rows = _rows(model, 20, 5)
    t = model.spline_time(model.seconds(rows.t_ns), params)
    R = model.rotation(params).evaluate(t, derivatives=0).R
    p = model.position(params).evaluate(t)
    M, lever = PlaneBlock.mount(params)
    c_map = np.einsum("nij,nj->ni", R, rows.c_scanner @ M.T + lever) + p
    rows = dataclasses.replace(rows, c0=c_map + np.cross(rows.n0, [0.3, -0.2, 0.1]))  # any point of the surface
    block = ControlPlaneBlock(model, rows, None)
    np.testing.assert_allclose(block.raw(params), 0.0, atol=1e-9)
    shifted = dict(params)
    shifted[POSITION] = ParameterBlock(POSITION, params[POSITION].value + 0.02 * rows.n0[0])
    sel = rows.plane == rows.plane[0]
    np.testing.assert_allclose(block.raw(shifted)[sel], 0.02, atol=1e-9)
    np.testing.assert_allclose(block.linearize(shifted, False).r[sel, 0], 0.02 / block.sigma[sel], rtol=1e-9)


@pytest.mark.parametrize("time_base", ["imu", "physical"])
def test_control_point_block_jacobians_match_central_differences(time_base: str) -> None:
    model, params = _model_params(5, time_base)
    params = _with_offsets(params, 3, 5, CONTROL_POINT_OFFSETS, (3, 3))
    obs = _target_obs(model, params, 12, 6)
    x = np.random.default_rng(7).normal(size=(3, 3)) * 10
    block = ControlPointBlock(model, obs, x, None)
    _check(block, params, [POSITION, ROTATION, L_SCANNER, BORESIGHT, CONTROL_POINT_OFFSETS])
    if time_base == "imu":
        _check(block, params, [IMU_DELAY], tol=2e-6)


def test_control_point_block_whitening_and_zero_residual() -> None:
    model, params = _model_params(6, "imu")
    params = _with_offsets(params, 3, 6, CONTROL_POINT_OFFSETS, (3, 3))
    params[CONTROL_POINT_OFFSETS].value[:] = 0.0
    obs = _target_obs(model, params, 9, 8)
    t = model.spline_time(model.seconds(obs.t_ns), params)
    R = model.rotation(params).evaluate(t, derivatives=0).R
    p = model.position(params).evaluate(t)
    M, lever = PlaneBlock.mount(params)
    truth = np.einsum("nij,nj->ni", R, obs.c_scanner @ M.T + lever) + p
    x = truth[:3]  # observations of point j at other times than the first: move them there
    obs = dataclasses.replace(obs, point=np.arange(9) % 3)
    c_s = np.einsum("nji,nj->ni", R, x[obs.point] - p) @ M - lever @ M  # M^T (R^T (x - p) - l)
    obs = dataclasses.replace(obs, c_scanner=c_s)
    block = ControlPointBlock(model, obs, x, None)
    np.testing.assert_allclose(block.raw(params), 0.0, atol=1e-9)
    W = block.whitening
    np.testing.assert_allclose(W @ obs.cov_map @ np.swapaxes(W, 1, 2), np.broadcast_to(np.eye(3), (9, 3, 3)), atol=1e-6)
