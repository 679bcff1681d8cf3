"""Robust and adaptive GNSS/INS filter on a car-like drive with known truth.

100 Hz IMU with 30 x the configured (datasheet) noise densities (in-vehicle vibration), 1 Hz
GNSS at 7 cm, no encoder, no head rotation; optionally a shock the IMU reports but the vehicle
does not follow (10 m/s^2 vertical half-sine over 0.15 s: about 1 m/s of velocity error), a
multipath stretch (fixes 5 m off for 10 s), or an IMU noise configured 100 x too small.
Figures measured with these seeds are quoted next to the asserts (the asserts leave margin).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from kls_fusion.config import replace
from kls_fusion.estimation.inertial.kalman import KalmanWarning, kalman_initialise, robust_weight
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.sim.kalman_synth import SynthSettings, make_dataset
from kls_fusion.types import ImuSamples

GNSS_SIGMA = 0.07
DURATION = 120.0
T_SHOCK = 0.4 * DURATION + 0.37


def _car(seed: int, *, noise: float = 30.0, cfg_noise: float = 1.0, shock: bool = True,
         jump: tuple[float, float, float] | None = None):
    s = SynthSettings(duration=DURATION, rate=100.0, gnss_rate=1.0, seed=seed, rotate=False, yaw0=0.3 + seed,
                      gnss_sigma_h=GNSS_SIGMA, gnss_sigma_v=GNSS_SIGMA,
                      gyro_density=1e-4 * noise, accel_density=1e-3 * noise)
    d = make_dataset(s)
    cfg = replace(d.cfg, imu={"gyro.noise_density": 1e-4 * cfg_noise, "accel.noise_density": 1e-3 * cfg_noise})
    accel = d.imu.accel.copy()
    if shock:
        x = (d.t - T_SHOCK) / 0.15
        on = (x >= 0) & (x <= 1)
        a_map = np.zeros((d.t.size, 3))
        a_map[on, 2] = 10.0 * np.sin(np.pi * x[on])
        accel += np.einsum("nji,nj->ni", d.R, a_map)  # in the IMU data only
    ep = d.epochs
    if jump is not None:
        t_g = (ep.t_ns - d.imu.t_ns[0]) * 1e-9
        enu = ep.enu.copy()
        enu[(t_g >= jump[0]) & (t_g < jump[0] + jump[1])] += [jump[2], 0.0, 0.0]
        ep = GnssEpochs(ep.t_ns, enu, ep.cov, ep.quality, ep.weight, ep.keep)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KalmanWarning)
        res = kalman_initialise(ImuSamples(d.imu.t_ns, d.imu.gyro, accel), ep, None, cfg, d.frame)
    return d, ep, res


def _rmse(d, res):
    e = res.poses.p - d.p[res.imu_index]
    return np.sqrt(np.mean(e**2, axis=0))


def _status(res):
    return {c["check"]: c["status"] for c in res.stats["checks"]}


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_vibration_and_shock_with_datasheet_noise_do_not_lock_out(seed):
    """Before: 286 of 352 fixes rejected on such data, errors of 12-450 m; now at the GNSS level."""
    d, _, res = _car(seed)
    st = res.stats
    # measured (seeds 0, 1, 2): RMSE 5.7/4.4/5.1, 5.7/4.9/5.3, 6.5/5.3/4.2 cm; all fixes used
    assert np.all(_rmse(d, res) < GNSS_SIGMA)
    assert st["epochs_used"] >= 0.9 * st["epochs_used_for_filter"]
    # the process noise was raised towards the data's (30 x the densities: a PSD factor of 900)
    assert st["adaptive"]["process_noise_factor_max"] >= 100.0
    assert st["gnss_agreement"]["normalized_rms_used"] < 1.3
    statuses = _status(res)
    assert statuses["kalman.gnss_agreement"] == "pass" and statuses["kalman.downweighted_fraction"] == "pass"
    # the shock is taken up by the interval before the next fix, not by a jump of the trajectory
    t = d.t[res.imu_index]
    near = (t > T_SHOCK - 2.0) & (t < T_SHOCK + 3.0)
    assert np.abs(res.poses.p[near] - d.p[res.imu_index][near]).max() < 0.35


@pytest.mark.slow  # fast loop: test_vibration_and_shock_with_datasheet_noise_do_not_lock_out[0]
def test_shock_with_right_noise_is_bridged():
    """With the right noise configured, the shock alone: old filter 1.4/0.8/1.1 m RMSE."""
    d, _, res = _car(0, cfg_noise=30.0)
    st = res.stats
    # measured: 5.4 / 4.2 / 4.7 cm, one process-noise inflation (alpha 420) at the fix after the shock
    assert np.all(_rmse(d, res) < GNSS_SIGMA)
    (ev,) = [e for e in st["events"] if e["kind"] == "process_noise_inflated"]
    assert abs((ev["t_ns"] - d.imu.t_ns[0]) * 1e-9 - T_SHOCK) < 1.5
    assert st["resets"] == 0 and st["epochs_used"] == st["epochs_used_for_filter"]


def test_multipath_stretch_is_downweighted_and_the_filter_recovers():
    """Fixes 5 m off for 10 s (datasheet-level IMU): old filter 1.4 m RMSE along the jump."""
    d, ep, res = _car(0, noise=1.0, shock=False, jump=(40.0, 10.0, 5.0))
    st = res.stats
    # measured: 3.2 / 3.8 / 4.1 cm; the 10 fixes of the stretch at weight < 0.5
    assert np.all(_rmse(d, res) < GNSS_SIGMA)
    bad_ids = {r["epoch"] for r in st["rejected"] if r["weight"] < 0.5}
    t_g = (ep.t_ns - d.imu.t_ns[0]) * 1e-9
    stretch = set(np.flatnonzero((t_g >= 40.0) & (t_g < 50.0)).tolist())
    assert len(stretch & bad_ids) >= 9 and len(bad_ids - stretch) <= 2
    assert st["resets"] == 0 and st["offsets_accepted"] == 0
    t = d.t[res.imu_index]
    gap = (t > 40.0) & (t < 50.0)
    assert np.abs(res.poses.p[gap] - d.p[res.imu_index][gap])[:, 0].max() < 0.15
    after = t > 52.0
    assert np.abs(res.forward.p[after] - d.p[res.imu_index][after]).max() < 0.3
    assert _status(res)["kalman.gnss_agreement"] == "pass"
    # 10 of 120 fixes far from the trajectory: below the warn level of kalman.gnss_disagreement
    assert st["gnss_agreement"]["fraction_beyond_5_sigma"] == pytest.approx(10 / 120, abs=0.02)
    assert _status(res)["kalman.gnss_disagreement"] == "pass"


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_checks_fire_when_the_imu_noise_is_configured_far_too_small(seed):
    """IMU noise configured 100 x too small (3000 x below the data): beyond the adaptive bound."""
    d, _, res = _car(seed, cfg_noise=0.01)
    st = res.stats
    statuses = _status(res)
    # measured (seed 0): RMSE 0.30 / 0.42 / 0.38 m, smoothed - used fixes 1.7 sigma (warn); (seed 1):
    # RMSE up to 1.9 m, 23 % of the fixes beyond 5 sigma (fail); the PSD factor at its bound
    assert (statuses["kalman.gnss_agreement"], statuses["kalman.gnss_disagreement"]) != ("pass", "pass")
    assert statuses["kalman.noise_adaptation"] == "warn"
    assert st["adaptive"]["process_noise_factor_max"] == pytest.approx(1.0e4)
    # the trajectory is worse than the fixes, and the step says so
    assert np.max(_rmse(d, res)) > GNSS_SIGMA


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_vibration_and_multipath_together_are_never_silently_wrong(seed):
    """Datasheet noise on 30 x noisier data and a multipath stretch: either the trajectory stays
    near the GNSS level or a check fails (measured: seed 0 3.8 m RMSE with 30 % of the fixes beyond
    5 sigma, fail; seed 1 6.7 / 8.9 / 5.1 cm)."""
    d, _, res = _car(seed, shock=False, jump=(40.0, 10.0, 5.0))
    statuses = _status(res)
    if np.max(_rmse(d, res)) > 3.0 * GNSS_SIGMA:
        assert "fail" in statuses.values()
    else:
        assert statuses["kalman.gnss_disagreement"] == "pass"


def test_robust_weight_is_one_inside_the_gate_and_never_zero():
    nis = np.array([0.0, 3.0, 16.27, 20.0, 1e3, 1e8])
    w = robust_weight(nis, 16.27)
    np.testing.assert_allclose(w[:3], 1.0)
    assert np.all(np.diff(w) <= 0) and np.all(w > 0)
    np.testing.assert_allclose(w[3], (16.27 / 20.0) ** 2)


@settings(max_examples=60, deadline=None)
@given(hst.lists(hst.floats(min_value=0.0, max_value=1e12, allow_nan=False), min_size=1, max_size=40),
       hst.floats(min_value=1.0, max_value=100.0))
def test_robust_weight_properties(nis, gate):
    w = robust_weight(np.array(nis), gate)
    assert np.all((w > 0) & (w <= 1))
    order = np.argsort(nis, kind="stable")
    assert np.all(np.diff(w[order]) <= 1e-15)  # never grows with the NIS


@settings(max_examples=40, deadline=None)
@given(hst.lists(hst.tuples(hst.floats(0.0, 1e9), hst.floats(0.0, 3.0), hst.floats(-5.0, 5.0)), min_size=1,
                 max_size=80))
def test_adaptive_factors_stay_within_their_bounds(epochs):
    from kls_fusion.estimation.inertial.kalman import Q_MAX, R_MAX, R_MIN, _Adaptive

    ad = _Adaptive(1)
    for nis, b, white in epochs:
        ad.feed(np.array([True]), np.array([nis]), np.array([b]), np.full((1, 3), white), 16.27)
        assert 1.0 <= ad.q[0] <= Q_MAX and R_MIN <= ad.lam[0] <= R_MAX
        assert np.isfinite(ad.q[0]) and np.isfinite(ad.lam[0])


def test_adaptive_process_noise_follows_correlated_excess_and_returns():
    """Blocks of NIS 10 with strongly correlated innovations raise q; consistent ones bring it down."""
    from kls_fusion.estimation.inertial.kalman import _Adaptive

    ad = _Adaptive(1)
    white = np.ones((1, 3)) * np.sqrt(10.0 / 3.0)  # NIS 10, lag-1 correlation 1
    for _ in range(10):
        ad.feed(np.array([True]), np.array([10.0]), np.array([0.3]), white, 16.27)
    assert ad.q[0] > 10.0 and ad.lam[0] == 1.0
    rng = np.random.default_rng(0)
    q_high = ad.q[0]
    for _ in range(60):
        w = rng.normal(size=(1, 3)) * 0.3  # NIS about 0.3, uncorrelated
        ad.feed(np.array([True]), np.array([float(np.sum(w * w))]), np.array([2.0]), w, 16.27)
    assert ad.q[0] < q_high
    # excess with uncorrelated innovations is put on the GNSS covariance, not on the IMU noise
    ad2 = _Adaptive(1)
    for i in range(10):
        w = np.array([[1.0, -1.0, 1.0]]) * (-1) ** i * np.sqrt(10.0 / 3.0)
        ad2.feed(np.array([True]), np.array([10.0]), np.array([0.3]), w, 16.27)
    assert ad2.q[0] == 1.0 and ad2.lam[0] > 1.5
