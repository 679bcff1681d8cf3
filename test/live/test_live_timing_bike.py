"""IMU delay from the head's reversals when the base itself yaws and rolls like a bicycle.

The base's yaw rate adds to the head rate in the gyro z; on a bicycle (rider sway at
~0.6 Hz, frame vibration up to 3.5 Hz, lean and heading rate in curves) it is as large as
the delay's signature at a reversal and in the same band.  The stream below is built from
an exact bicycle-like base attitude (ZYX Euler angles, the base's z rate from their
derivatives) and the synthetic head profile; the calibrator must recover the delay.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt
from support.live_streams import stream_arrays

from kls_fusion.live.imu_timing import ReversalCalibrator, fit_reversal
from kls_fusion.sim.analytic_run import SyntheticSettings, head_angle

NS = 1_000_000_000
G = 9.81


def _band(rng: np.random.Generator, n: int, rms: float, cutoff_hz: float, fs: float) -> np.ndarray:
    x = sosfiltfilt(butter(4, cutoff_hz, fs=fs, output="sos"), rng.normal(size=n))
    return rms * x / x.std()


def bicycle_stream(duration_s: float, delay_s: float, seed: int, *, period_s: float = 7.0, turns: bool = True,
                   sway_yaw_deg: float = 0.5, vib_yaw_deg: float = 0.1) -> dict[str, np.ndarray]:
    """Gyro z (stamped physical time + delay, 400 Hz) and encoder angles (100 Hz, wrapped).

    Base attitude: heading with a left or right corner every 23-45 s (up to 0.6 rad/s over
    3-5 s) and a 0.5 deg yaw sway at the pedalling half-frequency (0.58 Hz, wandering
    4 %) plus 0.1 deg RMS yaw vibration below 3.5 Hz; roll = lean -atan(v psi_dot / g) +
    1.2 deg sway + 0.15 deg vibration; pitch 0.15 deg vibration.  The base's rate about its
    own z axis (what the gyro z sees besides the head) is
    ``-pitch_dot sin(roll) + yaw_dot cos(pitch) cos(roll)``.
    """
    rng = np.random.default_rng(seed)
    fs = 400.0
    t = np.arange(0.0, duration_s, 1.0 / fs)
    n = t.size
    d2r = np.pi / 180.0
    v = 5.0
    psi_dot = np.zeros(n)
    tc = rng.uniform(5.0, 20.0)
    while turns and tc < duration_s:
        length = rng.uniform(3.0, 5.0)
        rate = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 0.6)
        u = np.clip((t - tc) / length, 0.0, 1.0)
        psi_dot += rate * np.sin(np.pi * u) ** 2
        tc += length + rng.uniform(20.0, 40.0)
    heading = np.cumsum(psi_dot) / fs
    phase = 2.0 * np.pi * np.cumsum(0.575 * (1.0 + 0.04 * _band(rng, n, 1.0, 0.1, fs))) / fs
    yaw = heading + sway_yaw_deg * d2r * np.sin(phase - 0.4) + _band(rng, n, vib_yaw_deg * d2r, 3.5, fs)
    roll = -np.arctan(v * psi_dot / G) + 1.2 * d2r * np.sin(phase + 0.3) + _band(rng, n, 0.15 * d2r, 3.5, fs)
    pitch = _band(rng, n, 0.15 * d2r, 3.5, fs)
    yaw_dot, pitch_dot = np.gradient(yaw, t), np.gradient(pitch, t)
    base_z = -pitch_dot * np.sin(roll) + yaw_dot * np.cos(pitch) * np.cos(roll)

    head = SyntheticSettings(reversal_period_s=period_s, ramp_s=0.8, head_phase_deg=-50.0)
    h = 1e-5
    theta_dot = (head_angle(head, t + h) - head_angle(head, t - h)) / (2.0 * h)
    scale, bias = 1.0 + 510e-6, -2.8e-3
    gyro_z = scale * (theta_dot + base_z) + bias + rng.normal(size=n) * 5.8e-5 * np.sqrt(fs)
    t_enc = np.arange(0.0, duration_s, 0.01)
    angle = (head_angle(head, t_enc) + np.pi) % (2.0 * np.pi) - np.pi
    t0 = 1_700_000_000 * NS
    return {
        "t_imu_ns": t0 + np.round((t + delay_s) * NS).astype(np.int64),
        "gyro_z": gyro_z,
        "base_z": base_z,
        "t_enc_ns": t0 + np.round(t_enc * NS).astype(np.int64),
        "angle": angle,
    }


def _stream(run: dict[str, np.ndarray], cal: ReversalCalibrator) -> list:
    return stream_arrays(cal, run["t_imu_ns"], run["gyro_z"], run["t_enc_ns"], run["angle"])


def test_bicycle_base_motion_is_large() -> None:
    """The premise: the base's z rate is of the size of the delay's signature (0.03 rad/s)."""
    run = bicycle_stream(60.0, 0.003, seed=11)
    assert 0.015 < np.std(run["base_z"] - np.convolve(run["base_z"], np.ones(800) / 800, mode="same")) < 0.06


@pytest.mark.parametrize("delay_s", [0.003, 0.0085])
def test_delay_recovered_under_bicycle_base_motion(delay_s: float) -> None:
    # one reversal gives the delay to ~1 ms here (the base rate in the ramp's band is unknown);
    # 47 reversals (a reversal every 5 s for 4 min) to ~0.15 ms
    run = bicycle_stream(240.0, delay_s, seed=11, period_s=5.0)
    ests = _stream(run, ReversalCalibrator(max_scale_error=0.003))
    assert len(ests) >= 40
    fused = ests[-1]
    assert abs(fused.delay_s - delay_s) < 3e-4
    # the fused sigma is honest (not the white-noise formal sigma, 20x too small here)
    assert 5e-5 < fused.delay_sigma_s < 2.5e-4
    assert abs(fused.delay_s - delay_s) < 4.0 * fused.delay_sigma_s


def test_white_noise_model_is_what_fails_on_the_bicycle() -> None:
    """The same reversals fitted with the plain (white-noise, quadratic base rate) model
    scatter by milliseconds, some beyond the +-20 ms search range; the base-rate noise
    model brings them to about a millisecond, with honest sigmas."""
    delay = 0.003
    run = bicycle_stream(150.0, delay, seed=11)
    t0 = int(run["t_enc_ns"][0])
    ti, te = (run["t_imu_ns"] - t0) / NS, (run["t_enc_ns"] - t0) / NS
    theta = np.unwrap(run["angle"])
    err_white, err_gls, z_gls = [], [], []
    for tc in np.arange(7.0, 146.0, 7.0):
        mi, me = np.abs(ti - tc) < 3.5, np.abs(te - tc) < 3.6
        args = (ti[mi] - tc, run["gyro_z"][mi], te[me] - tc, theta[me])
        white, gls = fit_reversal(*args, ar_order_s=0.0), fit_reversal(*args)
        assert gls is not None
        err_white.append(0.02 if white is None else white.delay_s - delay)  # None: off the search range
        err_gls.append(gls.delay_s - delay)
        z_gls.append((gls.delay_s - delay) / gls.delay_sigma_s)
    rms_white, rms_gls = (float(np.sqrt(np.mean(np.square(e)))) for e in (err_white, err_gls))
    assert rms_gls < 0.5 * rms_white
    assert rms_gls < 1.5e-3
    assert 0.5 < float(np.sqrt(np.mean(np.square(z_gls)))) < 1.6


def test_dropped_imu_samples() -> None:
    """A gap of dropped IMU samples inside the window (empty bins) changes the estimate by
    much less than its sigma."""
    run = bicycle_stream(20.0, 0.004, seed=3)
    t0 = int(run["t_enc_ns"][0])
    ti, te = (run["t_imu_ns"] - t0) / NS, (run["t_enc_ns"] - t0) / NS
    mi, me = np.abs(ti - 7.0) < 3.5, np.abs(te - 7.0) < 3.6
    args = (ti[mi] - 7.0, run["gyro_z"][mi], te[me] - 7.0, np.unwrap(run["angle"])[me])
    full = fit_reversal(*args)
    keep = ~((args[0] > -1.3) & (args[0] < -1.23)) & ~((args[0] > 2.0) & (args[0] < 2.05))
    gap = fit_reversal(args[0][keep], args[1][keep], args[2], args[3])
    assert full is not None and gap is not None
    assert abs(gap.delay_s - full.delay_s) < 0.2 * full.delay_sigma_s
