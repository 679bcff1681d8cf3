"""Strapdown mechanization: error-free IMU tracks the analytic truth; integration order; scan."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.estimation.inertial import strapdown as sd
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import earth_rate_enu, gravity_enu
from kls_fusion.sim.kalman_synth import ORIGIN, SynthSettings, attitude_errors, make_dataset


def _free_inertial(d):
    return sd.integrate(d.t, d.gyro_true, d.accel_true, d.R[0], d.v[0], d.p[0], np.array(ORIGIN))


@pytest.mark.parametrize("rotate", [True, False])
def test_error_free_imu_tracks_truth(rotate):
    d = make_dataset(SynthSettings(duration=60.0, noise=False, rotate=rotate, seed=2))
    tr = _free_inertial(d)
    pos = np.linalg.norm(tr.p_map - d.p, axis=1).max()
    att = np.linalg.norm(attitude_errors(tr.R_map_imu, d.R), axis=1).max()
    vel = np.linalg.norm(tr.v_map - d.v, axis=1).max()
    # measured: rotating 1.4 mm / 3.6e-6 rad, fixed head 1.1e-5 m / 1e-8 rad after 60 s (400 Hz)
    assert pos < (5e-3 if rotate else 1e-4)
    assert att < (1e-5 if rotate else 1e-7)
    assert vel < (3e-4 if rotate else 3e-6)


def test_integration_is_second_order():
    errs = []
    for rate in (200.0, 400.0):
        d = make_dataset(SynthSettings(duration=20.0, noise=False, rate=rate, seed=2))
        tr = _free_inertial(d)
        errs.append(np.linalg.norm(attitude_errors(tr.R_map_imu, d.R), axis=1).max())
    assert 3.0 < errs[0] / errs[1] < 5.0  # halving dt divides the error by ~4


def test_platform_at_rest_stays_at_rest():
    """Exact readings of a platform at rest (gravity incl. centrifugal, Earth rate) give no drift."""
    n, rate = 24001, 400.0
    t = np.arange(n) / rate
    R0 = so3.euler_zyx_to_matrix(0.02, -0.01, 1.1)
    p0 = np.array([30.0, -20.0, 5.0])
    w_ie = earth_rate_enu(np.radians(ORIGIN[0]))
    g = gravity_enu(p0[None], np.array(ORIGIN))[0]
    gyro = np.broadcast_to(R0.T @ w_ie, (n, 3))
    accel = np.broadcast_to(R0.T @ (-g), (n, 3))
    tr = sd.integrate(t, gyro, accel, R0, np.zeros(3), p0, np.array(ORIGIN))
    assert np.abs(tr.v_map).max() < 1e-7
    assert np.abs(tr.p_map - p0).max() < 2e-6
    assert np.linalg.norm(so3.log(tr.R_map_imu[-1] @ R0.T)) < 1e-10


@settings(max_examples=25, deadline=None)
@given(st.integers(min_value=1, max_value=70), st.integers(min_value=0, max_value=2**31))
def test_prefix_scan_equals_sequential_product(m, seed):
    rng = np.random.default_rng(seed)
    R = so3.exp(rng.normal(0, 1.0, (2, m, 3)))
    out = sd.cumulative_rotation_product(R)
    acc = R[:, 0]
    for j in range(m):
        if j:
            acc = acc @ R[:, j]
        np.testing.assert_allclose(out[:, j], acc, atol=1e-12)
    np.testing.assert_allclose(out[:, -1] @ np.swapaxes(out[:, -1], 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-13)


def test_rotation_increment_exact_for_linear_rate_about_a_fixed_axis():
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    rates = np.array([[1.0], [3.0]]) * axis  # rate grows linearly over the step
    phi = sd.rotation_increments(rates, np.array([0.01]))
    np.testing.assert_allclose(phi[0], 2.0 * 0.01 * axis, atol=1e-15)


def test_batched_propagation_equals_single():
    d = make_dataset(SynthSettings(duration=2.0, noise=False, seed=4))
    sl = slice(100, 300)
    yaws = np.array([0.0, 1.0, -2.5])
    R0 = so3.euler_zyx_to_matrix(0 * yaws, 0 * yaws, yaws) @ d.R[100]
    v0 = np.stack([d.v[100], d.v[100] + 1.0, d.v[100] - 0.5])
    p0 = np.stack([d.p[100], d.p[100] + 10.0, d.p[100]])
    bg = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 0, -2e-3]], dtype=float)
    om, f = sd.correct_imu(d.imu.gyro[sl], d.imu.accel[sl], bg, np.zeros((3, 3)))
    tb = sd.propagate(R0, v0, p0, d.t[sl], om, f, np.array(ORIGIN))
    for h in range(3):
        ts = sd.propagate(R0[h], v0[h], p0[h], d.t[sl], om[h], f[h], np.array(ORIGIN))
        np.testing.assert_allclose(tb.p_map[h], ts.p_map, atol=1e-9)
        np.testing.assert_allclose(tb.R_map_imu[h], ts.R_map_imu, atol=1e-12)


def test_correct_imu_inverts_the_measurement_model():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 3, (10, 3))
    b, s = rng.normal(0, 0.1, 3), rng.normal(0, 1e-3, 3)
    m = x * (1 + s) + b
    xg, xa = sd.correct_imu(m, m, b, b, s, s)
    np.testing.assert_allclose(xg, x, atol=1e-12)
    np.testing.assert_allclose(xa, x, atol=1e-12)


def test_gravity_gradient_matches_gravity_model():
    G = sd.gravity_gradient(np.array(ORIGIN))
    h = 10.0
    num = np.stack(
        [(gravity_enu(h * e[None], np.array(ORIGIN))[0] - gravity_enu(-h * e[None], np.array(ORIGIN))[0]) / (2 * h)
         for e in np.eye(3)],
        axis=1,
    )
    # the approximation neglects the latitude dependence of normal gravity (dg_z/dn ~ 8e-9 1/s^2)
    np.testing.assert_allclose(G, num, rtol=0.01, atol=2e-8)

