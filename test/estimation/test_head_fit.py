"""The axis tilt fitted to a trajectory's rates and the encoder (estimation.calibration.head_fit) on
synthetic rates with a known tilt: a smooth platform rate, the head reversing at +-150 deg/s."""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.calibration.head_fit import fit_axis_tilt
from kls_fusion.geometry.head import HeadModel


def _rates(tilt: np.ndarray, head_rate: float, seed: int = 0, noise: float = 2e-4):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 120.0, 0.02)
    # the head reverses every 15 s; the platform turns slowly (car-like yaw, small roll / pitch)
    rate = head_rate * np.sign(np.sin(2 * np.pi * t / 30.0) + 1e-9)
    enc = np.cumsum(rate) * 0.02
    w_base = np.stack([0.02 * np.sin(0.3 * t), 0.015 * np.cos(0.21 * t), 0.2 * np.sin(0.05 * t + 1.0)], axis=1)
    truth = HeadModel(tilt=tilt, encoder_offset=0.3)
    R_bi = truth.R_base_imu(enc)
    w_head = w_base + rate[:, None] * np.array([0.0, 0.0, 1.0])
    omega = np.einsum("nji,nj->ni", R_bi, w_head) + noise * rng.standard_normal((t.shape[0], 3))
    return t, omega, enc, rate


def test_fit_recovers_the_tilt_within_its_sigma() -> None:
    tilt = np.radians([0.21, -0.34])
    t, omega, enc, rate = _rates(tilt, np.radians(150.0))
    fit = fit_axis_tilt(HeadModel(encoder_offset=0.3), t, omega, enc, rate)
    assert fit.fitted and fit.n > 5000
    err = np.degrees(np.abs(fit.correction - tilt))
    assert np.all(err < 0.01)
    assert np.all(err < 4 * np.degrees(fit.sigma) + 1e-4) and np.all(np.degrees(fit.sigma) < 0.01)
    # from a start near the truth the correction is the remainder
    near = fit_axis_tilt(HeadModel(tilt=tilt + np.radians([0.05, 0.0]), encoder_offset=0.3), t, omega, enc, rate)
    assert np.all(np.degrees(np.abs(near.correction - np.radians([-0.05, 0.0]))) < 0.01)


def test_a_head_that_does_not_turn_gives_no_fit() -> None:
    t, omega, enc, rate = _rates(np.radians([0.2, 0.1]), 0.0)
    fit = fit_axis_tilt(HeadModel(), t, omega, enc, rate)
    assert not fit.fitted and "turns faster" in fit.reason and np.all(np.isinf(fit.sigma))
