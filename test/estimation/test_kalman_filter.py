"""GNSS/INS Kalman filter + RTS smoother on synthetic data with truth.

Figures measured with these seeds are quoted next to the asserts (the asserts leave margin).
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from kls_fusion.errors import DataError
from kls_fusion.estimation.inertial.kalman import KalmanWarning, kalman_initialise
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.geometry import so3
from kls_fusion.sim.kalman_synth import SynthSettings, attitude_errors, make_dataset
from kls_fusion.types import ImuSamples


def _errors(d, res):
    idx = res.imu_index
    e_p = res.poses.p - d.p[idx]
    e_a = attitude_errors(so3.quat_to_matrix(res.poses.q), d.R[idx])
    f_p = res.forward.p - d.p[idx]
    f_a = attitude_errors(so3.quat_to_matrix(res.forward.q), d.R[idx])
    return e_p, e_a, f_p, f_a


def _rms(x):
    return np.sqrt(np.mean(x**2, axis=0))


@pytest.fixture(scope="module")
def main_run():
    """60 s, moving, head turning, IMU delay 5 ms (known), encoder angles given."""
    d = make_dataset(SynthSettings(duration=60.0, seed=11, yaw0=1.0, head0=2.0, delay=0.005))
    res = kalman_initialise(d.imu, d.epochs, d.frame_angles, d.cfg, d.frame)
    return d, res


def test_smoothed_trajectory_accuracy(main_run):
    d, res = main_run
    e_p, e_a, f_p, f_a = _errors(d, res)
    rms_p, rms_a = _rms(e_p), np.degrees(_rms(e_a))
    # measured: position 3.7 / 3.5 / 16 mm (vertical: the unobservable vertical lever arm),
    # attitude 0.009 / 0.008 / 0.17 deg
    assert np.all(rms_p[:2] < 0.01) and rms_p[2] < 0.03
    assert np.all(rms_a[:2] < 0.03) and rms_a[2] < 0.4
    # the smoother beats the filter
    assert np.all(_rms(f_p) > rms_p) and np.all(_rms(f_a) > _rms(e_a))


def test_smoothed_covariance_is_consistent(main_run):
    d, res = main_run
    e_p, e_a, _, _ = _errors(d, res)
    z_p = _rms(e_p / res.sigma_position)
    z_a = _rms(e_a / res.sigma_attitude)
    # measured: position 0.96 / 0.83 / 0.34 (vertical sigma holds the lever-arm prior), attitude 0.93 / 0.98 / 1.26
    assert np.all((z_p[:2] > 0.4) & (z_p[:2] < 2.0)) and z_p[2] < 2.0
    assert np.all((z_a > 0.4) & (z_a < 2.5))
    # ROS covariance layout: (x, y, z, rotX, rotY, rotZ)
    np.testing.assert_allclose(np.sqrt(res.poses.cov[:, 0, 0]), res.sigma_position[:, 0])
    np.testing.assert_allclose(np.sqrt(res.poses.cov[:, 5, 5]), res.sigma_attitude[:, 2])
    # forward innovations: NIS of 3-dof residuals averages about 3
    assert 2.0 < res.stats["nis_mean"] < 4.0
    assert res.stats["epochs_updated"] >= 0.99 * res.stats["epochs_used_for_filter"]


def test_biases_scale_and_lever_arm_are_estimated(main_run):
    d, res = main_run
    idx = res.imu_index
    gb = _rms(res.gyro_bias - d.gyro_bias[idx])
    ab = _rms(res.accel_bias - d.accel_bias[idx])
    # measured: gyro 0.7 / 0.6 / 1.4 e-4 rad/s, accel 2.5 / 3.5 / 1.2 e-3 m/s^2 (priors 3e-3, 5e-2)
    assert np.all(gb < 5e-4) and np.all(ab < 1e-2)
    # the turning head makes the z gyro scale observable (prior sigma 1000 ppm)
    assert abs(res.gyro_scale[2] - d.gyro_scale[2]) < 2e-4 and res.sigma_gyro_scale[2] < 2e-4
    # the antenna circling the axis makes the horizontal lever arm observable; vertical stays at the prior
    assert np.all(np.abs(res.lever_arm[:2] - d.lever[:2]) < 3e-3) and np.all(res.sigma_lever_arm[:2] < 3e-3)
    assert res.sigma_lever_arm[2] > 0.5 * d.cfg.extrinsics.l_gnss_sigma


def test_output_times_and_alignment_report(main_run):
    d, res = main_run
    idx = res.imu_index
    delay_ns = int(round(d.cfg.imu.delay_s * 1e9))
    np.testing.assert_array_equal(res.poses.t_ns, d.imu.t_ns[idx] - delay_ns)
    assert res.poses.frame == "map" and res.poses.child == "imu"
    assert idx[0] == res.stats["first_imu_index"] and idx[-1] == len(d.imu) - 1
    a = res.alignment
    yaw_true = np.degrees(so3.matrix_to_euler_zyx(d.R[idx[0]])[2])
    assert abs((a["yaw_smoothed_deg"] - yaw_true + 180) % 360 - 180) < 0.5
    # encoder: the base heading of the truth (R_map_base) at the first sample
    base_true = np.degrees(so3.matrix_to_euler_zyx(d.R[idx[0]] @ so3.euler_zyx_to_matrix(0, 0, -_head0(d, idx[0])))[2])
    assert abs((a["base_yaw_smoothed_deg"] - base_true + 180) % 360 - 180) < 0.5


def _head0(d, j):
    from kls_fusion.sim.kalman_synth import head_profile

    s = SynthSettings(duration=60.0, seed=11, yaw0=1.0, head0=2.0, delay=0.005)
    return float(head_profile(np.array([d.t[j]]), s)[0][0])


@pytest.mark.slow  # fast loop: test_imu_gap_is_bridged_with_a_warning bridges a gap on the same filter
def test_gnss_outage_is_bridged():
    s = SynthSettings(duration=80.0, seed=12, yaw0=2.5, head0=0.5, outages=[(35.0, 20.0)])
    d = make_dataset(s)
    res = kalman_initialise(d.imu, d.epochs, None, d.cfg, d.frame)
    e_p, _, f_p, _ = _errors(d, res)
    t = d.t[res.imu_index]
    gap = (t >= 35.0) & (t < 55.0)
    h_err = np.linalg.norm(e_p[gap, :2], axis=1)
    # measured: smoothed max 6 cm, forward max 1.3 m, normalized smoothed max < 2
    assert h_err.max() < 0.15
    assert np.linalg.norm(f_p[gap, :2], axis=1).max() > 3.0 * h_err.max()
    assert np.abs(e_p[gap] / res.sigma_position[gap]).max() < 4.0
    assert res.sigma_position[gap, 0].max() > 3.0 * res.sigma_position[~gap, 0].max()  # sigma grows in the gap
    (outage,) = res.stats["gnss_outages"]
    assert outage["length_s"] == pytest.approx(20.14, abs=0.2)


@pytest.mark.slow  # fast loop: the rotating-head run of main_run
def test_fixed_head_no_rotation():
    d = make_dataset(SynthSettings(duration=60.0, seed=13, yaw0=-1.2, rotate=False))
    res = kalman_initialise(d.imu, d.epochs, None, d.cfg, d.frame)
    e_p, e_a, _, _ = _errors(d, res)
    # without rotation the horizontal lever arm stays near its (3.6 cm wrong) prior: the error
    # moves into the position, and the smoothed sigma says so
    assert np.abs(e_p / res.sigma_position).max() < 4.0
    assert np.all(_rms(e_p) < 0.06)
    assert np.all(res.sigma_lever_arm[:2] > 0.02)
    assert np.degrees(_rms(e_a)[2]) < 0.5


def _short(seed=21, **kw):
    s = SynthSettings(duration=30.0, seed=seed, yaw0=0.7, **kw)
    return make_dataset(s, solver={"kalman.heading_hypotheses": 1})  # coarse heading only: fast


def test_outlier_epoch_is_rejected():
    d = _short()
    bad = 100
    enu = d.epochs.enu.copy()
    enu[bad] += [1.0, -0.5, 0.3]
    ep = GnssEpochs(d.epochs.t_ns, enu, d.epochs.cov, d.epochs.quality, d.epochs.weight, d.epochs.keep)
    res = kalman_initialise(d.imu, ep, None, d.cfg, d.frame)
    rejected = [r["epoch"] for r in res.stats["rejected"]]
    assert bad in rejected and res.stats["epochs_rejected"] <= 3
    t_bad = (d.epochs.t_ns[bad] - d.imu.t_ns[0]) * 1e-9
    e_p, _, _, _ = _errors(d, res)
    near = np.abs(d.t[res.imu_index] - t_bad) < 1.0
    assert np.abs(e_p[near]).max() < 0.03


@pytest.mark.slow  # fast loop: test_outlier_epoch_is_rejected
def test_position_jump_does_not_lock_the_filter_out():
    """A 0.4 m jump of every later fix (e.g. a wrong ambiguity fix): the fixes after it are
    down-weighted while the filter coasts on the IMU, then taken up (at the latest as an accepted
    offset after kalman.OFFSET_ACCEPT_S = 15 s); the checks report the disagreement."""
    s = SynthSettings(duration=45.0, seed=22, yaw0=0.7)
    d = make_dataset(s, solver={"kalman.heading_hypotheses": 1})
    t_g = (d.epochs.t_ns - d.imu.t_ns[0]) * 1e-9
    enu = d.epochs.enu.copy()
    enu[t_g > 15.0] += [0.4, 0.0, 0.0]
    ep = GnssEpochs(d.epochs.t_ns, enu, d.epochs.cov, d.epochs.quality, d.epochs.weight, d.epochs.keep)
    res = kalman_initialise(d.imu, ep, None, d.cfg, d.frame)
    assert res.stats["epochs_rejected"] >= d.cfg.solver.kalman.max_rejections
    t = d.t[res.imu_index]
    truth = d.p[res.imu_index]
    # measured: the forward filter on the shifted fixes from 35 s (0.402 m mean offset), coasting
    # before (at most 0.17 m from the truth), the smoothed trajectory before the jump within 1.2 cm
    late = t > 37.0
    assert np.abs(res.forward.p[late] - (truth[late] + [0.4, 0.0, 0.0]))[:, 0].max() < 0.05
    coast = (t > 15.2) & (t < 30.0)
    assert np.abs(res.forward.p[coast] - truth[coast])[:, 0].max() < 0.25
    before = t < 14.9
    assert np.abs(res.poses.p[before] - truth[before])[:, 0].max() < 0.03
    assert res.stats["resets"] == 0
    statuses = {c["check"]: c["status"] for c in res.stats["checks"]}
    assert statuses["kalman.gnss_disagreement"] != "pass"


def test_imu_gap_is_bridged_with_a_warning():
    d = _short(seed=23)
    t = d.t
    keep = ~((t > 12.0) & (t < 12.3))
    imu = d.imu.select(keep)
    with pytest.warns(KalmanWarning, match="IMU gap"):
        res = kalman_initialise(imu, d.epochs, None, d.cfg, d.frame)
    (gap,) = res.stats["imu_gaps"]
    assert gap["length_s"] == pytest.approx(0.3, abs=1e-6)
    assert res.stats["epochs_in_imu_gaps"] >= 1
    idx = np.flatnonzero(keep)[res.imu_index]
    e_p = res.poses.p - d.p[idx]
    assert np.abs(e_p).max() < 0.05


@pytest.mark.slow  # fast loop: test_imu_gap_is_bridged_with_a_warning runs without frame angles
def test_frame_angles_are_optional_and_scale_states_can_be_off():
    d = _short(seed=24)
    from kls_fusion.config import replace

    cfg = replace(d.cfg, imu={"estimate_scale": False}, extrinsics={"estimate_l_gnss": False})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KalmanWarning)
        res = kalman_initialise(d.imu, d.epochs, None, cfg, d.frame)
    assert res.stats["states"] == 15
    assert res.gyro_scale is None and res.sigma_lever_arm is None
    np.testing.assert_allclose(res.lever_arm, cfg.extrinsics.l_gnss)
    e_p, _, _, _ = _errors(d, res)
    assert np.all(_rms(e_p) < 0.08)


def test_bad_inputs_raise_data_errors():
    d = _short(seed=25)
    e = d.epochs
    none_kept = GnssEpochs(e.t_ns, e.enu, e.cov, e.quality, e.weight, np.zeros(len(e), dtype=bool))
    with pytest.raises(DataError, match="usable"):
        kalman_initialise(d.imu, none_kept, None, d.cfg, d.frame)
    empty = e.kept().__class__(e.t_ns[:0], e.enu[:0], e.cov[:0], e.quality[:0], e.weight[:0], e.keep[:0])
    with pytest.raises(DataError, match="no GNSS epochs"):
        kalman_initialise(d.imu, empty, None, d.cfg, d.frame)
    late = GnssEpochs(e.t_ns + 10**12, e.enu, e.cov, e.quality, e.weight, e.keep)
    with pytest.raises(DataError, match="IMU time span"):
        kalman_initialise(d.imu, late, None, d.cfg, d.frame)
    t_ns = d.imu.t_ns.copy()
    t_ns[500] = t_ns[499]
    with pytest.raises(DataError, match="strictly increasing"):
        kalman_initialise(ImuSamples(t_ns, d.imu.gyro, d.imu.accel), e, None, d.cfg, d.frame)
