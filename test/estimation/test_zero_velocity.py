"""Zero-velocity residual of the base at standstill: Jacobians against central differences, and zero
on a standing base whose head turns with the imu off the axis (not on a creeping one)."""
from __future__ import annotations

import numpy as np
import pytest
from support.jacobian_checks import check_block, knot_clear_times, random_problem  # noqa: E402

from kls_fusion.errors import ConfigError
from kls_fusion.estimation.residuals.zero_velocity import ZeroVelocityResidual, standstill_times
from kls_fusion.estimation.solver.problem import ParameterBlock
from kls_fusion.estimation.spline.bspline import fit_grid
from kls_fusion.estimation.spline.so3_spline import fit_control_rotations
from kls_fusion.estimation.spline.trajectory import POSITION, ROTATION, TrajectoryModel
from kls_fusion.estimation.steps.gnss_imu import fit_position_control
from kls_fusion.geometry.head import rz

L_BASE_IMU = np.array([0.037, -0.026, 0.01])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_zero_velocity_jacobians(seed):
    model, params = random_problem(seed)
    t = knot_clear_times(model, 12, seed)
    check_block(ZeroVelocityResidual(model, t, L_BASE_IMU, 0.003), params)


@pytest.mark.parametrize("creep", [0.0, 0.02])
def test_a_standing_base_under_a_turning_head(creep):
    grid = fit_grid(0.0, 4.0, 0.0025)
    model = TrajectoryModel(0, grid, fit_grid(0.0, 4.0, 1.0))
    t = np.linspace(0.0, 4.0, 1601)
    theta = 2.6 * np.tanh(2.0 * (t - 2.0))  # the head's angle, rad: a reversal in the middle
    R = rz(theta + 0.3)
    p = np.array([10.0, -4.0, 1.0]) + creep * t[:, None] * np.array([1.0, 0.0, 0.0]) + R @ L_BASE_IMU
    params = {POSITION: ParameterBlock(POSITION, fit_position_control(model, t, p, None, 0.0)),
              ROTATION: ParameterBlock(ROTATION, fit_control_rotations(grid, t, R), manifold="so3")}
    ts = t[(t > 0.2) & (t < 3.8)]
    imu_speed = np.linalg.norm(np.gradient(p, t, axis=0), axis=1).max()
    assert imu_speed > 0.1  # the imu circles the axis
    lin = ZeroVelocityResidual(model, ts, L_BASE_IMU, 0.003).linearize(params, False)
    speed = np.linalg.norm(lin.raw, axis=1)
    assert np.allclose(speed, creep, atol=2e-4)


def test_sample_times_and_bad_keys():
    model = TrajectoryModel(0, fit_grid(0.0, 10.0, 0.01), fit_grid(0.0, 10.0, 1.0))
    t = standstill_times(model, ((1_000_000_000, 2_000_000_000), (9_500_000_000, 12_000_000_000)), 10.0)
    assert len(t) == 11 + 6 and t.max() < model.grid.t_end_s  # the second interval cut at the grid end
    with pytest.raises(ConfigError, match="standstill.sample_hz"):
        standstill_times(model, (), 0.0)
    with pytest.raises(ConfigError, match="standstill.zupt_sigma"):
        ZeroVelocityResidual(model, t, L_BASE_IMU, 0.0)
