"""Closed-form in-motion alignment: any heading, honest covariance, degenerate motion detected."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.live.alignment import align_in_motion
from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize

G = np.array([0.0, 0.0, -9.81])


def _window(settings: SyntheticSettings, t_end: float = 3.0, rate: float = 7.0):
    """Exact preintegration from the truth (constant gravity G) over a window."""
    run = synthesize(settings)
    idx = np.arange(0, int(t_end * 400) + 1, int(400 / rate))
    t = (run.truth.t_ns[idx] - run.truth.t_ns[0]) / 1e9
    R = so3.quat_to_matrix(run.truth.q[idx])
    p = run.truth.p[idx]
    v0 = run.truth_velocity[0]
    dR = np.einsum("ji,njk->nik", R[0], R)
    dP = np.einsum("ji,nj->ni", R[0], p - p[0] - np.outer(t, v0) - 0.5 * np.outer(t * t, G))
    l_g = np.asarray(settings.l_gnss)
    antenna = p + np.einsum("nij,j->ni", R, l_g)
    return t, antenna, dP, dR, l_g, R[0], p[0], v0


@pytest.mark.parametrize("yaw_deg", [-170.0, -60.0, 10.0, 95.0, 180.0])
def test_recovers_any_heading_exactly(yaw_deg: float) -> None:
    s = SyntheticSettings(duration_s=4.0, noise=False, initial_yaw_deg=yaw_deg, head_phase_deg=yaw_deg / 2)
    t, ant, dP, dR, l_g, R0, p0, v0 = _window(s)
    res = align_in_motion(t, ant, np.full(t.size, 0.01), dP, dR, l_g, G)
    assert np.degrees(np.linalg.norm(so3.log(res.R_map_imu @ R0.T))) < 1e-6
    assert np.linalg.norm(res.p_map_imu - p0) < 1e-6 and np.linalg.norm(res.v_map - v0) < 1e-6


def test_noise_error_within_reported_sigma() -> None:
    s = SyntheticSettings(duration_s=4.0, noise=False, initial_yaw_deg=40.0)
    t, ant, dP, dR, l_g, R0, _, _ = _window(s)
    rng = np.random.default_rng(7)
    z = []
    for _ in range(200):
        noisy = ant + rng.normal(0.0, 0.015, ant.shape)
        res = align_in_motion(t, noisy, np.full(t.size, 0.015), dP, dR, l_g, G)
        err = so3.log(res.R_map_imu @ R0.T)  # left perturbation, map axes
        z.append(err @ np.linalg.solve(res.cov_rot_map, err))
    # chi^2 with 3 dof: mean 3 (the variance factor is floored at 1, so slightly conservative)
    assert 1.5 < np.mean(z) < 3.6


def test_heading_unobservable_without_motion_or_circle() -> None:
    """A parked vehicle, a head that does not turn and an antenna on the axis: gravity fixes
    roll and pitch, nothing fixes heading -- the reported heading sigma says so."""
    s = SyntheticSettings(duration_s=4.0, noise=False, speed=0.0, wiggle_amplitude=0.0,
                          roll_pitch_amplitude_deg=0.0, rotate_head=False, l_gnss=(0.0, 0.0, 0.3),
                          r_axis_imu=(0.0, 0.0, 0.0))
    t, ant, dP, dR, l_g, R0, _, _ = _window(s)
    rng = np.random.default_rng(1)
    res = align_in_motion(t, ant + rng.normal(0, 0.01, ant.shape), np.full(t.size, 0.01), dP, dR, l_g, G)
    assert res.tilt_sigma_rad < np.radians(0.5)
    assert res.heading_sigma_rad > np.radians(30.0)


def test_rotating_head_alone_reveals_heading() -> None:
    """Parked vehicle, head turning: the antenna circle (r ~ 16 cm) gives heading."""
    s = SyntheticSettings(duration_s=4.0, noise=False, speed=0.0, wiggle_amplitude=0.0,
                          roll_pitch_amplitude_deg=0.0, initial_yaw_deg=120.0)
    t, ant, dP, dR, l_g, R0, _, _ = _window(s)
    rng = np.random.default_rng(2)
    res = align_in_motion(t, ant + rng.normal(0, 0.01, ant.shape), np.full(t.size, 0.01), dP, dR, l_g, G)
    assert res.heading_sigma_rad < np.radians(3.0)
    assert abs(so3.log(res.R_map_imu @ R0.T)[2]) < 4 * res.heading_sigma_rad


def test_imu_error_prior_mean_is_where_uninformed_errors_stay() -> None:
    from kls_fusion.live.alignment import align_with_imu_errors

    s = SyntheticSettings(duration_s=4.0, noise=False, initial_yaw_deg=30.0)
    t, ant, dP, dR, l_g, R0, p0, _ = _window(s)
    k = 7
    P_th, A_th = np.zeros((t.size, 3, k)), np.zeros((t.size, 3, k))
    P_th[:, :, 6] = np.outer(t * t, [0.0, 0.0, 1.0])  # only the last error enters the data (its truth: 0)
    mean = np.array([0.0, 0.0, 0.0, 1e-3, -2e-3, 5e-4, 0.0])
    sigma = np.array([0.1, 0.1, 0.1, 5e-3, 5e-3, 5e-3, 1e-3])
    res = align_with_imu_errors(t, ant, np.full(t.size, 0.01), dP, dR, P_th, A_th, sigma, l_g, G, prior_mean=mean)
    np.testing.assert_allclose(res.theta[:6], mean[:6], atol=1e-9)  # the data say nothing about them
    assert abs(res.theta[6]) < 1e-6  # the data's error is the data's
    assert np.degrees(np.linalg.norm(so3.log(res.R_map_imu @ R0.T))) < 1e-4
    zero = align_with_imu_errors(t, ant, np.full(t.size, 0.01), dP, dR, P_th, A_th, sigma, l_g, G)
    np.testing.assert_allclose(zero.theta[:6], 0.0, atol=1e-9)
