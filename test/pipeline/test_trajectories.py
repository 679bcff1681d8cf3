"""The run's views of a step's trajectory: the modelled antenna, pose and 1-sigma of step 2's
samples against an analytic trajectory, and the GNSS fit of the used epochs."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.errors import ConfigError
from kls_fusion.estimation.inertial.kalman import KalmanResult
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.geometry import so3
from kls_fusion.pipeline.trajectories import KalmanTrajectory, gnss_fit, sample_rate
from kls_fusion.types import PoseSamples

T0 = 1_700_000_000_000_000_000
DT = 5_000_000  # 200 Hz samples
V = np.array([3.0, -1.0, 0.2])  # m/s
RATE = np.array([0.0, 0.0, 0.5])  # rad/s about up
L_GNSS = np.array([0.1, -0.2, 1.5])  # imu axes, m


def _truth(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = (t_ns - T0) * 1e-9
    return np.array([10.0, 20.0, 30.0]) + s[:, None] * V, so3.exp(s[:, None] * RATE)


def _kalman(n: int = 400) -> KalmanTrajectory:
    t = T0 + DT * np.arange(n, dtype=np.int64)
    p, R = _truth(t)
    z = np.zeros((n, 3))
    sigma_p = np.column_stack([np.full(n, 0.01), np.full(n, 0.02), 0.001 * np.arange(n)])
    res = KalmanResult(poses=PoseSamples(t, p, so3.matrix_to_quat(R)), velocity=np.tile(V, (n, 1)), gyro_bias=z,
                       accel_bias=z, sigma_position=sigma_p, sigma_velocity=z, sigma_attitude=sigma_p * 1e-3,
                       lever_arm=L_GNSS, sigma_lever_arm=None, gyro_scale=None, sigma_gyro_scale=None,
                       accel_scale=None, sigma_accel_scale=None, forward=PoseSamples(t, p, so3.matrix_to_quat(R)),
                       imu_index=np.arange(n))
    return KalmanTrajectory(res)


def test_the_kalman_antenna_is_the_interpolated_position_plus_the_nearest_rotation_times_the_lever_arm() -> None:
    kf = _kalman()
    t0, t1 = kf.time_range_ns()
    t = np.array([t0 - 1, t0, t0 + DT // 3, t0 + 2 * DT // 3 + 7 * DT, t1, t1 + 1], dtype=np.int64)
    antenna = kf.antenna_at(t)
    assert np.all(np.isnan(antenna[[0, -1]]))
    p_true, _ = _truth(t[1:-1])
    nearest = T0 + DT * np.round((t[1:-1] - T0) / DT).astype(np.int64)
    _, R_near = _truth(nearest)
    np.testing.assert_allclose(antenna[1:-1], p_true + R_near @ L_GNSS, atol=1e-9)  # linear motion: exact
    p, R = kf.trajectory_at(t[1:-1])
    np.testing.assert_allclose(p, p_true, atol=1e-9)
    np.testing.assert_allclose(R, R_near, atol=1e-12)
    sig = kf.sigma_at(t[1:-1])
    assert sig is not None
    np.testing.assert_allclose(sig[0][:, 2], 0.001 * (nearest - T0) / DT, atol=1e-12)


def test_the_gnss_fit_takes_the_used_epochs_within_the_trajectory() -> None:
    kf = _kalman()
    t0, t1 = kf.time_range_ns()
    t = np.linspace(t0 - DT * 20, t1 + DT * 20, 60).astype(np.int64) // DT * DT  # some outside, on the samples
    p, R = _truth(t)
    error = np.random.default_rng(3).normal(0, 0.02, (len(t), 3))
    n = len(t)
    keep = np.ones(n, dtype=bool)
    keep[5] = False
    weight = np.full(n, 2.0)
    weight[7] = 0.0
    cov = np.tile(np.diag([4e-4, 4e-4, 9e-4]), (n, 1, 1))
    epochs = GnssEpochs(t, p + R @ L_GNSS + error, cov, np.zeros(n, dtype=np.int8), weight, keep)
    fit = gnss_fit(epochs, kf)
    used = keep & (weight > 0) & (t >= t0) & (t <= t1)
    assert 0 < len(fit) == int(np.count_nonzero(used)) < n - 2
    np.testing.assert_array_equal(fit.t_ns, t[used])
    np.testing.assert_allclose(fit.residual, error[used], atol=1e-9)
    np.testing.assert_allclose(fit.cov, cov[used] / 2.0)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "fast", None])
def test_a_sample_rate_must_be_positive_and_names_its_key(bad: object) -> None:
    with pytest.raises(ConfigError, match="solver.output_rate_hz"):
        sample_rate(bad, "solver.output_rate_hz")
    assert sample_rate("50", "solver.output_rate_hz") == 50.0
