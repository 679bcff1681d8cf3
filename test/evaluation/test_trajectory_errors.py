"""Trajectory errors of known perturbations; interpolation of the truth; TUM round trip."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.errors import DataError
from kls_fusion.evaluation.trajectory_errors import (
    format_trajectory_table,
    interpolate_poses,
    sigma_consistency,
    trajectory_errors,
)
from kls_fusion.geometry import so3
from kls_fusion.io.tum import read_tum, write_tum
from kls_fusion.types import PoseSamples

T0 = 1_718_000_000_000_000_000


def _truth(rate_hz: float = 100.0, duration: float = 30.0) -> PoseSamples:
    """A platform driving a circle, the head rotating at 150 deg/s, some roll and pitch."""
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    p = np.column_stack([20 * np.cos(0.05 * t), 20 * np.sin(0.05 * t), 1.5 + 0.1 * np.sin(t)])
    yaw = np.radians(150.0) * t
    R = so3.euler_zyx_to_matrix(0.05 * np.sin(0.7 * t), 0.03 * np.cos(0.4 * t), yaw)
    return PoseSamples(T0 + np.round(t * 1e9).astype(np.int64), p, so3.matrix_to_quat(R))


def test_known_position_and_heading_perturbation() -> None:
    truth = _truth()
    est_t = truth.t_ns[5:-5:3]
    p_true, q_true, ok = interpolate_poses(truth, est_t)
    assert ok.all()
    dp = np.array([0.012, -0.034, 0.021])
    dyaw = np.radians(0.05)
    # perturb heading about the map's up axis: R_est = Rz(dyaw) R_true
    R_est = so3.exp(np.array([0.0, 0.0, dyaw])) @ so3.quat_to_matrix(q_true)
    est = PoseSamples(est_t, p_true + dp, so3.matrix_to_quat(R_est))
    err = trajectory_errors(est, truth)
    np.testing.assert_allclose(err.position, np.broadcast_to(dp, err.position.shape), atol=1e-12)
    s = err.summary()
    assert s["position_3d"]["rmse"] == pytest.approx(np.linalg.norm(dp))
    assert s["position_east"]["rmse"] == pytest.approx(0.012)
    assert s["position_up"]["max_abs"] == pytest.approx(0.021)
    np.testing.assert_allclose(err.angle_deg, 0.05, atol=1e-9)
    # a rotation about the vertical changes heading only, by the same angle (ZYX Euler)
    np.testing.assert_allclose(err.rpy_deg[:, 2], 0.05, atol=1e-6)
    assert np.abs(err.rpy_deg[:, :2]).max() < 1e-4
    assert "heading" in format_trajectory_table(err)


def test_body_roll_error_and_wrapping() -> None:
    truth = _truth()
    R_t = so3.quat_to_matrix(truth.q)
    roll, pitch, yaw = so3.matrix_to_euler_zyx(R_t)
    est = PoseSamples(truth.t_ns, truth.p, so3.matrix_to_quat(so3.euler_zyx_to_matrix(roll + 0.001, pitch, yaw)))
    err = trajectory_errors(est, truth)
    np.testing.assert_allclose(err.rpy_deg, np.broadcast_to([np.degrees(0.001), 0, 0], err.rpy_deg.shape), atol=1e-9)
    # heading crossing +-180 deg must not produce 360 deg errors
    assert np.abs(err.rpy_deg[:, 2]).max() < 1e-9


def test_interpolation_is_exact_for_linear_motion_and_constant_rate() -> None:
    t = np.arange(0, 11) * 100_000_000 + T0
    w = np.array([0.1, -0.2, 0.3])  # rad/s constant body rate -> slerp is exact
    q = so3.rotvec_to_quat(np.outer((t - T0) * 1e-9, w))
    p = np.outer((t - T0) * 1e-9, [1.0, 2.0, -0.5])
    truth = PoseSamples(t, p, q)
    query = T0 + np.array([50_000_000, 123_456_789, 999_999_999])
    p_i, q_i, ok = interpolate_poses(truth, query)
    s = (query - T0) * 1e-9
    np.testing.assert_allclose(p_i, np.outer(s, [1.0, 2.0, -0.5]), atol=1e-12)
    np.testing.assert_allclose(so3.quat_to_matrix(q_i), so3.exp(np.outer(s, w)), atol=1e-12)


def test_stamps_outside_or_in_gaps_are_dropped() -> None:
    truth = _truth(duration=10.0)
    keep = (truth.t_ns < T0 + 4_000_000_000) | (truth.t_ns > T0 + 6_000_000_000)  # 2 s gap
    gappy = truth.select(keep)
    est_t = T0 + np.array([-1, 1_000_000_000, 5_000_000_000, 9_000_000_000, 20_000_000_000], dtype=np.int64)
    est = PoseSamples(est_t, np.zeros((5, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    err = trajectory_errors(est, gappy, max_gap_s=1.0)
    assert err.n_dropped == 3 and np.array_equal(err.t_ns, est_t[[1, 3]])


def test_no_time_overlap_is_a_data_error() -> None:
    truth = _truth(duration=5.0)
    est = PoseSamples(truth.t_ns + 60_000_000_000, truth.p, truth.q)
    with pytest.raises(DataError, match="do not overlap in time"):
        trajectory_errors(est, truth)


def test_tum_files_round_trip_into_errors(tmp_path: Path) -> None:
    truth = _truth(duration=5.0)
    est = PoseSamples(truth.t_ns[::2], truth.p[::2] + [0.0, 0.0, 0.05], truth.q[::2])
    write_tum(tmp_path / "truth.tum", truth)
    write_tum(tmp_path / "est.tum", est)
    err = trajectory_errors(read_tum(tmp_path / "est.tum"), read_tum(tmp_path / "truth.tum"))
    np.testing.assert_allclose(err.position[:, 2], 0.05, atol=2e-6)  # TUM files keep 1 um
    assert err.angle_deg.max() < 1e-5


def test_sigma_consistency_of_known_errors() -> None:
    rng = np.random.default_rng(7)
    n = 4000
    t = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    R = so3.euler_zyx_to_matrix(np.zeros(n), np.zeros(n), np.linspace(0, 3, n))
    truth = PoseSamples(t, rng.normal(size=(n, 3)), so3.matrix_to_quat(R))
    sig_p, sig_a = np.array([0.01, 0.02, 0.04]), np.array([0.002, 0.002, 0.01])  # m, deg
    dth = np.radians(rng.normal(size=(n, 3)) * sig_a + [0.0, 0.0, 0.005])  # a constant heading offset too
    est = PoseSamples(t, truth.p + rng.normal(size=(n, 3)) * sig_p * 2.0,  # twice the claimed error
                      so3.matrix_to_quat(so3.exp(dth) @ R))
    c = sigma_consistency(est, np.tile(sig_p, (n, 1)), np.tile(sig_a, (n, 1)), np.array([0.0, 0.0, 0.001]), truth)
    assert c["n"] == n
    assert np.allclose(c["rms_normalized_position_enu"], 2.0, rtol=0.05)
    assert np.allclose(c["rms_normalized_attitude_enu"][:2], 1.0, rtol=0.05)
    assert c["rms_normalized_attitude_enu"][2] == pytest.approx(np.sqrt(1.0 + 0.25), rel=0.05)
    assert c["mean_rotation_error_deg"][2] == pytest.approx(0.005, abs=5e-4)
    assert c["median_sigma_position_m"] == pytest.approx(sig_p.tolist())


def test_live_pose_errors_are_nan_without_truth_never_extrapolated() -> None:
    from kls_fusion.live.feed import pose_errors

    truth = _truth(duration=5.0)
    t = truth.t_ns[[0, 10, -1]]
    est_t = np.r_[truth.t_ns[0] - 1_000_000, t, truth.t_ns[-1] + 3_000_000]
    p_true, q_true, ok = interpolate_poses(truth, est_t)
    assert ok.tolist() == [False, True, True, True, False]
    est = PoseSamples(est_t, np.zeros((5, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (5, 1)))
    est.p[ok] = p_true + [0.0, 0.03, 0.04]
    est.q[ok] = so3.matrix_to_quat(so3.exp(np.array([0.0, 0.0, 0.01])) @ so3.quat_to_matrix(q_true))
    err, heading = pose_errors(est, truth)
    assert np.isnan(err[[0, 4]]).all() and np.isnan(heading[[0, 4]]).all()
    np.testing.assert_allclose(err[1:4], 0.05, atol=1e-12)
    np.testing.assert_allclose(heading[1:4], 0.01, atol=1e-12)
