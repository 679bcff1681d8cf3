"""Initial alignment: closed-form pieces and the heading bank from random headings."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.estimation.inertial import alignment as al
from kls_fusion.estimation.inertial.kalman import KalmanWarning, kalman_initialise
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import gravity_enu
from kls_fusion.sim.kalman_synth import SynthSettings, attitude_errors, make_dataset

angles = st.floats(min_value=-0.5, max_value=0.5)


@settings(max_examples=30, deadline=None)
@given(angles, angles, st.floats(min_value=-3.1, max_value=3.1))
def test_tilt_from_gravity_recovers_roll_pitch(roll, pitch, yaw):
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    f = R.T @ np.array([0.0, 0.0, 9.81])  # specific force of a platform at rest
    r, p, y = so3.matrix_to_euler_zyx(al.tilt_from_gravity(f))
    assert abs(r - roll) < 1e-12 and abs(p - pitch) < 1e-12 and abs(y) < 1e-12


def test_wahba_recovers_a_rotation_from_noisy_pairs():
    rng = np.random.default_rng(1)
    R = so3.exp(rng.normal(0, 1.0, 3))
    U = rng.normal(0, 1.0, (50, 3))
    Y = U @ R.T + rng.normal(0, 1e-3, (50, 3))
    R_est, sv = al.wahba(Y, U)
    assert np.linalg.norm(so3.log(R_est @ R.T)) < 1e-3
    assert np.isclose(np.linalg.det(R_est), 1.0) and np.all(sv > 0)


def test_with_yaw_keeps_tilt_and_sets_yaw():
    R = so3.euler_zyx_to_matrix(0.1, -0.2, 0.7)
    out = al.with_yaw(np.broadcast_to(R, (3, 3, 3)), np.array([-2.0, 0.0, 3.0]))
    r, p, y = so3.matrix_to_euler_zyx(out)
    np.testing.assert_allclose(r, 0.1)
    np.testing.assert_allclose(p, -0.2)
    np.testing.assert_allclose(y, [-2.0, 0.0, 3.0], atol=1e-12)


def test_heading_hypotheses_and_selection():
    yaws = al.heading_hypotheses(3.0, 12)
    assert yaws[0] == pytest.approx(3.0)
    steps = np.angle(np.exp(1j * np.diff(yaws)))
    np.testing.assert_allclose(steps, np.pi / 6)
    scores = np.full(12, 100.0)
    scores[4], scores[5], scores[9] = 0.0, 3.0, 40.0  # 5 is a neighbour of 4, 9 is far
    best, margin = al.select_hypothesis(yaws, scores, exclusion=np.radians(45.0))
    assert best == 4 and margin == pytest.approx(40.0)
    assert al.hypothesis_score(np.array([1e6]), np.array([0.0]))[0] == al.NIS_CAP


def test_fit_initial_pv_exact_for_consistent_data():
    rng = np.random.default_rng(2)
    R = so3.exp(rng.normal(0, 1, (2, 3)))
    tau = np.linspace(0, 2, 15)
    u = rng.normal(0, 1, (15, 3))
    p0, v0 = np.array([1.0, 2.0, 3.0]), np.array([-0.5, 4.0, 0.1])
    y = p0 + np.outer(tau, v0) + u @ R[1].T
    p, v = al.fit_initial_pv(R, tau, y, u, static=False)
    np.testing.assert_allclose(p[1], p0, atol=1e-12)
    np.testing.assert_allclose(v[1], v0, atol=1e-12)
    assert np.linalg.norm(p[0] - p0) > 0.1  # the wrong attitude gives another fit


def _window(d, seconds):
    n = int(seconds * 400) + 1
    t = d.t[:n]
    R_rel = al.relative_rotations(t, d.imu.gyro[:n])
    c = np.einsum("mij,mj->mi", R_rel, d.imu.accel[:n])
    tg = (d.epochs.t_ns - d.imu.t_ns[0]) * 1e-9
    sel = tg <= t[-1]
    return t, R_rel, c, tg[sel], d.epochs.enu[sel]


@pytest.mark.parametrize("static_s, rotate", [(6.0, True), (6.0, False), (0.0, True)])
def test_detect_static(static_s, rotate):
    d = make_dataset(SynthSettings(duration=12.0, static_s=static_s, rotate=rotate, seed=5))
    t, _, c, tg, enu = _window(d, 10.0)
    g = float(np.linalg.norm(gravity_enu(enu[:1], np.array(d.cfg.frame.origin_lla))[0]))
    n = al.detect_static(t, c, g, accel_std=0.1, antenna_t=tg, antenna_enu=enu, lever_h=0.16)
    if static_s:
        assert static_s - 0.5 <= t[n - 1] <= static_s + 1.5  # the ramp starts gently
    else:
        assert n == 0


def test_position_match_in_motion():
    d = make_dataset(SynthSettings(duration=12.0, noise=False, seed=6, yaw0=-2.2, head0=1.0))
    t, R_rel, c, tg, enu = _window(d, 10.0)
    g = gravity_enu(enu[:1], np.array(d.cfg.frame.origin_lla))[0]
    out = al.position_match(t, R_rel, d.imu.accel[: t.shape[0]] - d.accel_bias[0], tg, enu, d.lever, g)
    err = attitude_errors(out.R_map_imu[None], d.R[:1])[0]
    assert np.degrees(abs(err[2])) < 0.5  # heading from accelerations and the antenna circle
    assert np.degrees(np.hypot(err[0], err[1])) < 0.2
    assert np.linalg.norm(out.p_map - d.p[0]) < 0.05
    assert np.linalg.norm(out.v_map - d.v[0]) < 0.05
    assert not out.static and out.heading_sigma < np.radians(2.0)


@pytest.mark.parametrize("rotate", [True, False])
def test_static_match_heading_from_the_antenna_circle(rotate):
    d = make_dataset(SynthSettings(duration=8.0, static_s=7.0, rotate=rotate, seed=7, yaw0=2.0))
    t, R_rel, c, tg, enu = _window(d, 6.0)
    near = np.searchsorted(t, tg).clip(0, t.shape[0] - 1)
    out = al.static_match(c.mean(axis=0), R_rel[near], enu, d.lever, 6.0, 0.005)
    err = attitude_errors(out.R_map_imu[None], d.R[:1])[0]
    assert np.degrees(np.hypot(err[0], err[1])) < 0.3
    if rotate:
        assert np.degrees(abs(err[2])) < 2.0 and out.heading_sigma < np.radians(3.0)
    else:  # a fixed antenna says nothing about the heading
        assert out.heading_sigma == np.pi


SCENARIOS = {
    "moving_rotating": dict(duration=45.0, static_s=0.0, ramp_s=0.0, rotate=True),
    "static_rotating": dict(duration=45.0, static_s=6.0, rotate=True),
    # 35 s standstill, fixed head: no heading information in the nominal 30 s window; the
    # coarse heading is unobservable, the bank decides and extends its window into the motion
    "long_static_fixed_head": dict(duration=70.0, static_s=35.0, rotate=False),
}


# fast loop: the bank's selection in test_heading_hypotheses_and_selection, the static match in
# test_static_match_heading_from_the_antenna_circle, a whole alignment in test_kalman_filter's main_run
@pytest.mark.slow
@pytest.mark.parametrize("scenario, seed", [("moving_rotating", 0), ("static_rotating", 1), ("long_static_fixed_head", 2)])
def test_alignment_from_random_headings(scenario, seed):
    rng = np.random.default_rng(100 + seed)
    s = SynthSettings(seed=seed, yaw0=rng.uniform(-np.pi, np.pi), head0=rng.uniform(-np.pi, np.pi),
                      head_phase=rng.uniform(0, 30), **SCENARIOS[scenario])
    d = make_dataset(s)
    with warnings.catch_warnings():
        warnings.simplefilter("error", KalmanWarning)  # no ambiguity warning expected
        res = kalman_initialise(d.imu, d.epochs, None, d.cfg, d.frame)
    a = res.alignment
    window = d.cfg.solver.kalman.alignment_window_s
    assert a["window_s"] == window and len(a["scores"]) == d.cfg.solver.kalman.heading_hypotheses
    idx = res.imu_index
    yaw_true = np.degrees(so3.matrix_to_euler_zyx(d.R[idx[0]])[2])
    d_chosen = abs((a["yaw_deg"] - yaw_true + 180) % 360 - 180)
    assert d_chosen <= 7.6 + 5.0  # the best sector (half spacing 7.5 deg) or its neighbour edge
    assert a["margin"] > 50.0
    e_fwd = attitude_errors(so3.quat_to_matrix(res.forward.q), d.R[idx])
    e_sm = attitude_errors(so3.quat_to_matrix(res.poses.q), d.R[idx])
    after = d.t[idx] > a["window_used_s"] + 1.0
    # measured (these seeds): forward 0.82 / 0.71 / 0.19 deg, smoothed 0.38 / 0.19 / 0.04 deg
    assert np.degrees(np.abs(e_fwd[after, 2]).max()) < 1.0
    assert np.degrees(np.abs(e_sm[:, 2]).max()) < 0.5
    assert abs((a["yaw_smoothed_deg"] - yaw_true + 180) % 360 - 180) < 0.5
    if scenario == "long_static_fixed_head":
        assert a["coarse_heading_sigma_deg"] == 180.0 and a["static"]
        assert s.static_s < a["window_used_s"] <= 4 * window  # extended into the motion
    else:
        assert a["window_used_s"] == pytest.approx(window, abs=0.2)
