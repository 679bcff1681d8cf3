"""A synthetic IMU + encoder recording of the rotating head with exact truth, for the rotation
calibration's tests and bench (``kls-fusion calibrate``).

Independent of the estimator: the head rate is a smoothed square wave with cosine ramps
integrated analytically, the IMU is mounted on the head with a small misalignment R_c (so the
rotation axis in imu axes is a = R_c^T e_z), and the gyro measures
(I + S) R_c^T (theta_dot e_z + R_z(theta)^T omega_base) + b + noise at the physical time
stamp - delay.  Encoder: 100 Hz, 1e-5 rad noise, published wrapped.
"""
from __future__ import annotations

import math

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import OMEGA_EARTH
from kls_fusion.types import FrameAngles, ImuSamples

W_E = OMEGA_EARTH  # rad/s
T0 = 1_700_000_000_000_000_000
DEG = math.pi / 180.0


def smooth_square(t: np.ndarray, half_period: float, ramp_s: float, first: float, n_rev: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """f(t) in [-1, 1] (starts at +1, reverses at first + k half_period with a cosine ramp of
    ramp_s) and its exact integral F(t) = int_0^t f."""
    c = first + half_period * np.arange(n_rev)
    jump = -2.0 * (-1.0) ** np.arange(n_rev)
    u = (t[:, None] - c[None, :]) / ramp_s
    uc = np.clip(u, -0.5, 0.5)
    step = 0.5 * (1.0 - np.cos(np.pi * (uc + 0.5)))
    step_int = np.where(u < -0.5, 0.0, np.where(u > 0.5, u, (uc + 0.5) / 2 - np.sin(np.pi * (uc + 0.5)) / (2 * np.pi)))
    return 1.0 + step @ jump, t + ramp_s * (step_int @ jump)


def make_recording(
    *, duration: float = 120.0, delay: float = 0.003, scale_z: float = 500e-6,
    bias: tuple[float, float, float] = (1e-3, -2e-3, 3e-3), tilt: tuple[float, float] = (2e-3, -1e-3),
    rate_deg: float = 150.0, half_period: float = 15.0, ramp_s: float = 0.4, imu_rate: float = 400.0,
    enc_rate: float = 100.0, enc_noise: float = 1e-5, noise_density: float = 1e-4, base: str = "static",
    lat_deg: float = 48.0, constant: bool = False, wrap: str | None = "pi", enc_sign: int = 1, seed: int = 0,
) -> tuple[ImuSamples, FrameAngles, dict]:
    """Synthetic IMU + encoder recording and its truth (see module docstring)."""
    rng = np.random.default_rng(seed)
    w = rate_deg * DEG
    n_rev = 0 if constant else int(duration / half_period) + 2

    def head(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if n_rev == 0:
            return np.full(t.shape, w), w * t
        f, F = smooth_square(t, half_period, ramp_s, 7.0, n_rev)
        return w * f, w * F

    def base_rate(t: np.ndarray) -> np.ndarray:  # omega of the base in base axes, rad/s
        if base == "static":  # Earth rate, level base heading 0.7 rad
            wie = W_E * np.array([0.0, math.cos(lat_deg * DEG), math.sin(lat_deg * DEG)])
            return np.tile(so3.exp(np.array([0.0, 0.0, 0.7])).T @ wie, (t.shape[0], 1))
        out = np.zeros((t.shape[0], 3))
        out[:, 0] = 0.05 * np.sin(2 * np.pi * t / 3.1)
        out[:, 1] = 0.04 * np.sin(2 * np.pi * t / 4.3 + 1.0)
        out[:, 2] = 0.2 * np.sin(2 * np.pi * t / 7.0) + 0.1 * np.sin(2 * np.pi * t / 23.0 + 1.0)
        return out

    n = int(duration * imu_rate)
    s = np.arange(n) / imu_rate
    t = s - delay  # physical sampling time
    rate, theta = head(t)
    wb = base_rate(t)
    c, sn = np.cos(theta), np.sin(theta)
    w_head = np.column_stack([c * wb[:, 0] + sn * wb[:, 1], -sn * wb[:, 0] + c * wb[:, 1], wb[:, 2] + rate])
    R_c = so3.exp(np.array([-tilt[1], tilt[0], 0.0]))  # head -> imu misalignment
    w_imu = w_head @ R_c  # rows R_c^T w
    gyro = w_imu * (1.0 + np.array([0.0, 0.0, scale_z])) + np.asarray(bias)
    gyro = gyro + rng.normal(0.0, noise_density * math.sqrt(imu_rate), gyro.shape)
    imu = ImuSamples(T0 + np.round(s * 1e9).astype(np.int64), gyro, np.tile([0.0, 0.0, 9.81], (n, 1)))
    te = np.arange(int(duration * enc_rate)) / enc_rate + 0.0013
    _, th_e = head(te)
    ang = enc_sign * th_e + 0.3 + rng.normal(0.0, enc_noise, te.shape)
    if wrap == "pi":
        ang = (ang + np.pi) % (2 * np.pi) - np.pi
    elif wrap == "2pi":
        ang = ang % (2 * np.pi)
    frames = FrameAngles(T0 + np.round(te * 1e9).astype(np.int64), ang)
    a = R_c.T @ np.array([0.0, 0.0, 1.0])
    truth = {"delay": delay, "scale_z": scale_z, "bias": np.asarray(bias, dtype=float), "tilt": a[:2],
             "earth_z": W_E * math.sin(lat_deg * DEG), "rate": w}
    return imu, frames, truth
