"""The vehicle constraint point fitted from a drive with known truth, and the check of a configured one."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.calibration.vehicle_point import check_vehicle_point, constraint_rows, fit_vehicle_point
from kls_fusion.geometry import so3

P_TRUE = np.array([-0.8, 0.06, -1.7])  # rear-axle centre from the base origin, base axes


def _drive(turns: bool, seed: int = 1, n: int = 6000, dt: float = 0.01):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    yaw_rate = 0.25 * np.sin(2 * np.pi * t / 20.0) if turns else np.zeros(n)
    roll = 0.01 * np.sin(2 * np.pi * t / 1.7)
    pitch = 0.008 * np.sin(2 * np.pi * t / 2.3 + 1.0) if turns else np.zeros(n)  # pitching sees P_x too
    yaw = np.cumsum(yaw_rate) * dt
    R = so3.euler_zyx_to_matrix(roll, pitch, yaw)
    # body rate from finite differences of R (base axes)
    omega = np.zeros((n, 3))
    omega[1:-1] = so3.log(np.einsum("nji,njk->nik", R[:-2], R[2:])) / (2 * dt)
    omega[0], omega[-1] = omega[1], omega[-2]
    speed = 8.0 + 2.0 * np.sin(2 * np.pi * t / 30.0)
    v_P = speed[:, None] * R[:, :, 0]  # P moves along the vehicle's x axis
    v_origin = v_P - np.einsum("nij,nj->ni", R, np.cross(omega, P_TRUE))
    v_meas = v_origin + rng.normal(0, 0.01, (n, 3))
    bumps = rng.choice(n, 30, replace=False)
    v_meas[bumps, 2] += rng.normal(0, 0.5, 30)  # potholes: vertical outliers
    return R, v_meas, omega


def test_fit_recovers_the_point_from_a_drive_with_turns():
    R, v, w = _drive(turns=True)
    fit = fit_vehicle_point(R, v, w)
    assert np.all(np.isfinite(fit.sigma))
    err = fit.point - P_TRUE
    assert np.abs(err).max() < 0.1, (fit.point, fit.sigma)
    # the reported 1-sigma is honest (error within 4 sigma) and small where the drive determines it
    assert np.all(np.abs(err) < 4 * fit.sigma + 1e-3)
    rows = constraint_rows(R, v, w)
    assert check_vehicle_point(P_TRUE, fit, rows).status == "pass"
    wrong = check_vehicle_point(np.array([0.6, 0.0, -1.75]), fit, rows)
    assert wrong.status == "warn" and "live.nhc.point_base" in wrong.reason and "-0.8" in wrong.reason


def test_a_straight_level_drive_does_not_determine_the_longitudinal_component():
    # only roll: neither yaw (lateral slip) nor pitch (vertical motion) reaches P_x
    R, v, w = _drive(turns=False)
    fit = fit_vehicle_point(R, v, w)
    assert not np.isfinite(fit.sigma[0])
    assert np.isfinite(fit.sigma[2]) and abs(fit.point[2] - P_TRUE[2]) < 0.15
    chk = check_vehicle_point(np.array([0.0, 0.06, -1.7]), fit, constraint_rows(R, v, w))
    assert chk.status == "pass"  # what the drive cannot see is not judged


def test_too_slow_a_drive_is_not_judged():
    R, v, w = _drive(turns=True)
    fit = fit_vehicle_point(R, v * 0.1, w)  # below the minimum speed throughout
    assert fit.n == 0 and not np.isfinite(fit.sigma).any()
    assert check_vehicle_point(P_TRUE, fit, constraint_rows(R, v * 0.1, w)).status == "pass"


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_fit_over_seeds(seed):
    R, v, w = _drive(turns=True, seed=seed)
    fit = fit_vehicle_point(R, v, w)
    assert np.abs(fit.point - P_TRUE).max() < 0.1


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_encoder_zero_offset_and_pitch_misalignment_from_the_drive(seed):
    """The base frame computed with a wrong encoder zero (and a pitched mount): the vehicle's frame is
    R_map_base' Rz(-d_yaw) Ry(d_pitch); the fit finds both (the encoder-offset correction is d_yaw)."""
    R, v, w = _drive(turns=True, seed=seed)
    rng = np.random.default_rng(seed)
    d_yaw, d_pitch = np.radians(rng.uniform(-1, 1)), np.radians(rng.uniform(-0.5, 0.5))
    M = (so3.exp(np.array([0.0, 0.0, -d_yaw])) @ so3.exp(np.array([0.0, d_pitch, 0.0]))).T
    R_wrong = R @ M
    w_wrong = w @ M  # the rate in the computed frame's axes: M^T w
    fit = fit_vehicle_point(R_wrong, v, w_wrong, misalignment=True)
    assert abs(np.degrees(fit.yaw - d_yaw)) < 0.02 and abs(np.degrees(fit.pitch - d_pitch)) < 0.02
    assert np.degrees(fit.yaw_sigma) < 0.02 and abs(fit.yaw - d_yaw) < 4 * fit.yaw_sigma + 1e-5
    assert np.abs(fit.point - M.T @ P_TRUE).max() < 0.1
    # without the misalignment columns the wrong frame shows as a poor fit
    plain = fit_vehicle_point(R_wrong, v, w_wrong)
    assert plain.rms > 1.5 * fit.rms
