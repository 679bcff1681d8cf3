"""Custom factors of the live smoother: Jacobians against central differences through retract."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, L, S, V, X

from kls_fusion.estimation.residuals.numdiff import numerical_jacobian
from kls_fusion.live.factors import joint_prior_factor, scaled_imu_factor, velocity_constraint_factor


def _pim(scale_z: float = 0.0, bias_gz: float = 0.0) -> gtsam.PreintegratedCombinedMeasurements:
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(1e-6 * np.eye(3))
    params.setGyroscopeCovariance(1e-8 * np.eye(3))
    params.setIntegrationCovariance(1e-10 * np.eye(3))
    params.setBiasAccCovariance(1e-8 * np.eye(3))
    params.setBiasOmegaCovariance(1e-10 * np.eye(3))
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    w = np.array([0.03, -0.02, 2.6])
    w_meas = w.copy()
    w_meas[2] = (1.0 + scale_z) * w[2] + bias_gz
    for _ in range(57):
        pim.integrateMeasurement(np.array([0.4, 0.2, 9.85]), w_meas, 0.0025)
    return pim


def _values() -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.02, -0.03, 1.1), np.array([1.0, 2.0, 0.5])))
    v.insert(V(0), np.array([7.0, 3.0, 0.1]))
    v.insert(X(1), gtsam.Pose3(gtsam.Rot3.RzRyRx(0.025, -0.028, 1.47), np.array([2.0, 2.4, 0.51])))
    v.insert(V(1), np.array([7.1, 2.9, 0.12]))
    v.insert(B(0), gtsam.imuBias.ConstantBias(np.array([0.01, -0.02, 0.03]), np.array([1e-3, -2e-3, 3e-3])))
    v.insert(B(1), gtsam.imuBias.ConstantBias(np.array([0.011, -0.02, 0.03]), np.array([1e-3, -2e-3, 3.1e-3])))
    v.insert(S(0), np.array([4e-4]))
    return v


def _retract_key(values: gtsam.Values, key: int, dx: np.ndarray) -> gtsam.Values:
    out = gtsam.Values(values)
    if key in (X(0), X(1)):
        out.update(key, values.atPose3(key).retract(dx))
    elif key in (B(0), B(1)):
        b = values.atConstantBias(key).vector() + dx
        out.update(key, gtsam.imuBias.ConstantBias(b[:3], b[3:]))
    else:
        out.update(key, values.atVector(key) + dx)
    return out


def _check_jacobians(factor: gtsam.CustomFactor, values: gtsam.Values, dims: list[int]) -> None:
    keys = list(factor.keys())
    lin = factor.linearize(values)  # whitened A; compare with the whitened error's derivative
    A, _ = lin.jacobian()
    col = 0
    for key, d in zip(keys, dims):
        num = numerical_jacobian(lambda vals: factor.whitenedError(vals), values, dim=d,
                                 retract=lambda vals, dx, key=key: _retract_key(vals, key, dx))
        ana = A[:, col:col + d]
        col += d
        assert np.allclose(ana, num, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(num).max())), gtsam.DefaultKeyFormatter(key)


def test_scaled_imu_factor_jacobians() -> None:
    pim = _pim()
    f = scaled_imu_factor((X(0), V(0), X(1), V(1), B(0), B(1), S(0)), pim, 2.6)
    _check_jacobians(f, _values(), [6, 3, 6, 3, 6, 6, 1])


def test_scaled_imu_factor_is_combined_factor_at_zero_scale() -> None:
    pim = _pim()
    vals = _values()
    vals.update(S(0), np.zeros(1))
    f = scaled_imu_factor((X(0), V(0), X(1), V(1), B(0), B(1), S(0)), pim, 2.6)
    base = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    assert np.isclose(f.error(vals), base.error(vals), rtol=1e-12)


def test_scale_state_explains_a_scale_error() -> None:
    """Data measured with a +600 ppm gyro-z scale: the factor at S = 600e-6 matches the
    prediction from error-free data; at S = 0 the rotation error is ~ 600e-6 * 2.6 * 0.14 rad."""
    s_true = 600e-6
    pim_bad = _pim(scale_z=s_true)
    pim_good = _pim()
    vals = gtsam.Values()
    x0 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.0, 0.0, 0.3), np.zeros(3))
    v0 = np.array([5.0, 0.0, 0.0])
    zero = gtsam.imuBias.ConstantBias()
    nav = pim_good.predict(gtsam.NavState(x0, v0), zero)
    vals.insert(X(0), x0)
    vals.insert(V(0), v0)
    vals.insert(X(1), nav.pose())
    vals.insert(V(1), nav.velocity())
    vals.insert(B(0), zero)
    vals.insert(B(1), zero)
    w_z = (1.0 + s_true) * 2.6
    f = scaled_imu_factor((X(0), V(0), X(1), V(1), B(0), B(1), S(0)), pim_bad, w_z)
    vals.insert(S(0), np.array([s_true]))
    e_right = f.unwhitenedError(vals)
    vals.update(S(0), np.zeros(1))
    e_zero = f.unwhitenedError(vals)
    assert np.linalg.norm(e_right[0:3]) < 2e-7
    assert np.isclose(np.linalg.norm(e_zero[0:3]), s_true * 2.6 * 57 * 0.0025, rtol=0.02)


def test_joint_prior_factor_jacobians_and_mahalanobis() -> None:
    rng = np.random.default_rng(4)
    Bm = rng.normal(size=(19, 19))
    cov = Bm @ Bm.T * 1e-3 + np.diag(np.r_[np.full(6, 1e-4), np.full(3, 1e-3), np.full(6, 1e-5), 1e-8,
                                            np.full(3, 1e-4)])
    vals = _values()
    vals.insert(L(0), np.array([0.1, 0.05, 0.3]))
    pose0 = vals.atPose3(X(0)).retract(np.array([0.01, -0.02, 0.03, 0.1, -0.05, 0.02]))
    lever0 = np.array([0.11, 0.04, 0.31])
    f = joint_prior_factor((X(0), V(0), B(0)), pose0, vals.atVector(V(0)) + 0.1,
                           vals.atConstantBias(B(0)), [(S(0), np.array([1e-4])), (L(0), lever0)], cov)
    _check_jacobians(f, vals, [6, 3, 6, 1, 3])
    # at the mean the error vanishes; elsewhere 2 * error = Mahalanobis distance
    at_mean = gtsam.Values()
    at_mean.insert(X(0), pose0)
    at_mean.insert(V(0), vals.atVector(V(0)) + 0.1)
    at_mean.insert(B(0), vals.atConstantBias(B(0)))
    at_mean.insert(S(0), np.array([1e-4]))
    at_mean.insert(L(0), lever0)
    assert f.error(at_mean) < 1e-20
    d = np.r_[pose0.localCoordinates(vals.atPose3(X(0))), -0.1 * np.ones(3), np.zeros(6), 4e-4 - 1e-4,
              vals.atVector(L(0)) - lever0]
    assert np.isclose(2.0 * f.error(vals), d @ np.linalg.solve(cov, d), rtol=1e-8)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("rows", [(1, 2), (0, 1, 2)])
def test_velocity_constraint_factor_jacobians(rows: tuple[int, ...]) -> None:
    vals = _values()
    f = velocity_constraint_factor((X(1), V(1)), _rz(0.7), np.array([0.05, -0.12, 0.03]), rows,
                                   [0.1, 0.05, 0.2][:len(rows)])
    _check_jacobians(f, vals, [6, 3])


def test_velocity_constraint_factor_error_is_the_base_velocity() -> None:
    """A base moving along its x axis with the head at theta: zero NHC error; a lateral
    velocity of the base shows up as e_y, a vertical one as e_z (m/s, unwhitened)."""
    theta = 1.3
    R_map_base = gtsam.Rot3.RzRyRx(0.02, -0.01, 0.4).matrix()
    R_map_imu = R_map_base @ _rz(theta)  # R_base_imu = Rz(theta)
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose3(gtsam.Rot3(R_map_imu), np.array([3.0, 1.0, 0.0])))
    v_base = np.array([7.0, 0.0, 0.0])
    vals.insert(V(0), R_map_base @ v_base)
    f = velocity_constraint_factor((X(0), V(0)), _rz(theta), np.zeros(3), (1, 2), [0.1, 0.1])
    assert np.allclose(f.unwhitenedError(vals), 0.0, atol=1e-12)
    vals.update(V(0), R_map_base @ np.array([7.0, 0.3, -0.2]))
    assert np.allclose(f.unwhitenedError(vals), [0.3, -0.2], atol=1e-12)
    with pytest.raises(ValueError, match="positive sigmas"):
        velocity_constraint_factor((X(0), V(0)), np.eye(3), np.zeros(3), (1, 2), [0.1, 0.0])
