"""End-to-end GNSS/IMU adjustment on an analytic trajectory (gnss_imu_truth.py): a car with
turns, the head rotating at up to 150 deg/s, exact IMU through the strapdown model with
scale factors, random-walk biases, a 2 ms delay and white noise, noisy 7 Hz (or 1 Hz) GNSS;
the initial trajectory is the truth with 5 cm / 0.3 deg smooth errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from kls_fusion.config import Config, replace  # noqa: E402
from kls_fusion.errors import DataError  # noqa: E402
from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu  # noqa: E402
from kls_fusion.geometry import so3  # noqa: E402
from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init  # noqa: E402


def _cfg(ds, sigma_knots: int = 24):
    # prior lever arm a few cm off the truth, as a tape measurement would be
    # the synthetic fixes have white errors: the error model says so (no correlated part)
    return replace(Config(), extrinsics={"l_gnss": (ds.l_gnss + [0.02, -0.01, 0.03]).tolist()},
                   solver={"max_bias_sigma_knots": sigma_knots}, gnss={"correlated.fraction": 0.0})


def _errors(ds, res, margin: int = 40):
    tt = ds.imu.t_ns[margin:-margin] - int(ds.delay_s * 1e9)
    est, tru = res.poses(tt), ds.true_poses(tt)
    dp = np.sqrt(np.mean((est.p - tru.p) ** 2, axis=0))
    dR = so3.log(so3.quat_to_matrix(est.q) @ np.swapaxes(so3.quat_to_matrix(tru.q), 1, 2))  # about map axes
    return dp, np.degrees(np.sqrt(np.mean(dR**2, axis=0))), tt


def _within(est, truth, sigma, k: float = 3.0) -> bool:
    return bool(np.all(np.abs(np.asarray(est) - np.asarray(truth)) <= k * np.asarray(sigma)))


@pytest.fixture(scope="module")
def run400():
    ds = make_dataset(8.0, 400.0, 7.0, seed=0)
    res = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds), ds.frame, perturbed_init(ds))
    return ds, res


def test_adjustment_400hz_recovers_truth(run400) -> None:
    ds, res = run400
    assert res.lm["converged"]
    assert res.lm["iterations"] <= 8
    dp, drot, _ = _errors(ds, res)
    s = res.sigmas
    assert np.all(dp[:2] < 0.01) and dp[2] < 0.04  # vertical shares the l_g,z ambiguity
    spread = res.pose_spread
    assert np.all(dp < 3 * spread.position_sigma().mean(axis=0))
    # attitude: in 8 s the delay (sigma ~3 ms) and heading trade off through the head's
    # rotation (heading error = head rate x delay error); the reported 1-sigma includes it
    assert np.all(drot[:2] < 0.2)
    assert np.all(drot < 3 * spread.attitude_sigma_deg().mean(axis=0))
    assert _within(res.l_gnss, ds.l_gnss, s["l_gnss"])
    assert np.all(s["l_gnss"][:2] < 0.01)  # the head's rotation makes the horizontal lever arm observable
    assert _within(res.gyro_scale, ds.gyro_scale, s["gyro_scale"])
    assert _within(res.accel_scale, ds.accel_scale, s["accel_scale"])
    assert _within(res.delay_s, ds.delay_s, s["imu_delay"])
    tb = s["bias_knot_times_s"] - ds.delay_s
    assert _within(s["gyro_bias_at_knots"], ds.bias_at("gyro", tb), s["gyro_bias"])
    assert _within(s["accel_bias_at_knots"], ds.bias_at("accel", tb), s["accel_bias"])
    # normalized GNSS residuals are consistent with the message covariance
    assert 0.5 < res.stats["gnss"]["chi2_per_dof"] < 2.0


def test_result_api_and_report(run400) -> None:
    ds, res = run400
    _, _, tt = _errors(ds, res)
    t = tt[::50]
    v_true = ds.truth.position(ds.seconds(t), 1)
    assert np.abs(res.velocity(t) - v_true).max() < 0.05
    q = res.poses(t).q
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.allclose(so3.quat_to_matrix(q), res.rotation_matrices(t), atol=1e-12)
    gb = res.gyro_bias(t)
    assert np.all(np.abs(gb - ds.bias_at("gyro", ds.seconds(t))) < 3 * res.sigmas["gyro_bias"].max(axis=0))
    lo, hi = res.time_range_ns()
    with pytest.raises(DataError, match="outside the adjusted range"):
        res.poses(np.array([hi + 10_000_000_000]))
    rep = res.to_report()
    text = json.dumps(rep)  # plain JSON for report.json
    assert "gyro_scale_sigma_ppm" in text
    assert {"gyro", "accel", "gnss"} <= set(rep["residuals"])
    hist = rep["convergence"]["history"]
    assert hist[-1]["cost"] < 1e-3 * hist[0]["cost"]


@pytest.mark.slow  # fast loop: test_adjustment_400hz_recovers_truth
def test_adjustment_100hz_imu_1hz_gnss_fixed_calibration() -> None:
    ds = make_dataset(20.0, 100.0, 1.0, seed=3)
    cfg = _cfg(ds, sigma_knots=3)
    cfg = replace(cfg, imu={"estimate_scale": False, "estimate_delay": False, "delay_s": ds.delay_s})
    # with scale factors fixed at zero the truth's 100-450 ppm act as a small model error
    res = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds, rate=50.0))
    assert res.info["imu_rate_hz"] == pytest.approx(100.0)
    assert res.info["n_gnss_used"] == len(ds.epochs)
    assert np.all(res.gyro_scale == 0.0) and res.delay_s == ds.delay_s
    dp, drot, _ = _errors(ds, res, margin=20)
    assert np.all(dp[:2] < 0.02) and dp[2] < 0.05
    assert np.all(drot[:2] < 0.1)
    assert "gyro_scale" not in res.sigmas and "l_gnss" in res.sigmas


def test_gnss_outliers_are_downweighted() -> None:
    ds = make_dataset(10.0, 100.0, 7.0, seed=5)
    enu = ds.epochs.enu.copy()
    bad = np.array([10, 30, 50])
    enu[bad] += [0.8, -0.5, 1.0]  # gross errors (50-100 sigma)
    ds.epochs.enu[:] = enu
    res = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds, sigma_knots=2), ds.frame, perturbed_init(ds))
    assert res.stats["gnss"]["downweighted"] >= 3
    dp, _, _ = _errors(ds, res, margin=20)
    assert np.all(dp[:2] < 0.02)


def test_too_few_gnss_epochs_is_a_data_error() -> None:
    ds = make_dataset(2.0, 100.0, 7.0, seed=1)
    ds.epochs.keep[:] = False
    with pytest.raises(DataError, match="usable GNSS epochs"):
        adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds), ds.frame, perturbed_init(ds))


def test_motion_priors_make_the_problem_regular() -> None:
    """IMU samples sit on the knots, so the last control points are seen by no sample:
    without the weak jerk / angular-acceleration priors the normal matrix is singular."""
    from kls_fusion.errors import EstimationError

    ds = make_dataset(3.0, 100.0, 7.0, seed=2)
    off = replace(_cfg(ds, sigma_knots=1), solver={"jerk_prior_density": 0.0, "angular_acceleration_prior_density": 0.0})
    with pytest.raises(EstimationError, match="not (positive definite|observable)|singular"):
        adjust_gnss_imu(ds.imu, ds.epochs, off, ds.frame, perturbed_init(ds))
    res = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds, sigma_knots=1), ds.frame, perturbed_init(ds))
    # the priors' share of the cost is negligible: they do not bend the motion
    assert res.stats["jerk_prior"]["chi2_per_dof"] < 1e-2
    assert res.stats["angular_acceleration_prior"]["chi2_per_dof"] < 1e-2


def test_initial_fit_reproduces_quadratic_motion_and_constant_rotation_rate() -> None:
    """The least-squares fit of the control points to sampled poses is exact for motion the
    splines represent exactly (quadratic position: zero jerk; constant body rate)."""
    from kls_fusion.estimation.spline.bias_model import bias_grid
    from kls_fusion.estimation.spline.bspline import fit_grid
    from kls_fusion.estimation.spline.trajectory import TrajectoryModel
    from kls_fusion.estimation.steps.gnss_imu import fit_position_control, fit_rotation_control

    t = np.arange(0.0, 2.0, 0.0025)
    grid = fit_grid(t[0], t[-1], 0.0025, margin_segments=2)
    model = TrajectoryModel(0, grid, bias_grid(grid.t0_s, grid.t_end_s, 1.0))
    p = np.stack([3.0 * t, 1.0 - 0.5 * t**2, 0.1 * t + 0.2 * t**2], axis=1)
    v = np.stack([np.full_like(t, 3.0), -t, 0.1 + 0.4 * t], axis=1)
    ctrl = fit_position_control(model, t, p, v, 100.0)
    from kls_fusion.estimation.spline.bspline import RdSpline
    spl = RdSpline(grid, ctrl, 4)
    assert np.abs(spl.evaluate(t) - p).max() < 1e-9
    assert np.abs(spl.evaluate(t, 2) - [0.0, -1.0, 0.4]).max() < 1e-5
    w = np.array([0.3, -2.6, 0.1])
    R = so3.exp(np.outer(t, w))
    ctrlR = fit_rotation_control(model, t, R, 10.0)
    from kls_fusion.estimation.spline.so3_spline import So3Spline
    ev = So3Spline(grid, ctrlR, 3).evaluate(t)
    assert np.abs(so3.log(np.swapaxes(R, 1, 2) @ ev.R)).max() < 1e-9
    assert np.abs(ev.omega - w).max() < 1e-6
