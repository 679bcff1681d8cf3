"""Standstill detection from the IMU, the encoder and the GNSS: the intervals a vehicle stood still.

While the vehicle stands the head may keep turning, so the IMU alone does not rest: the rate test
uses the gyro with the head's rotation removed, ``omega - encoder_rate * a`` with ``a`` the rotation
axis in imu axes (:attr:`kls_fusion.geometry.head.HeadModel.axis_imu`; default imu z), whose norm is
the base's rate.  An axis tilt left in ``a`` is a constant offset in imu axes, which the window mean
removes except around the head's reversals.  Per window of ``window_s`` (moving, on the IMU's grid):

* rate: RMS of that rate about its window mean below ``rate_threshold`` (rad/s) -- a standing
  vehicle's engine vibration is small and zero-mean, a moving one's turns and bumps are not;
* specific force: the window's standard deviation of |f| below ``accel_threshold`` (m/s^2).

A sample is at standstill when both tests pass; runs shorter than ``min_duration_s`` are dropped.  A
smooth creep passes both, so each run is then checked against the GNSS where fixes cover it: the
antenna's horizontal speed from the run's first to its last fix (a long baseline: the fixes' noise
divides by the run's duration) must stay below ``speed_threshold`` (m/s), else the run is dropped.

The thresholds default to values well above a MEMS IMU's white noise over a 1 s window
(0.005 deg/s/sqrt(Hz) at 400 Hz gives ~1.5e-3 rad/s per sample) and below a vehicle in motion.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS = 1_000_000_000


@dataclass(frozen=True)
class StandstillOptions:
    """Thresholds of :func:`detect_standstill` (units in the names)."""

    window_s: float = 1.0
    rate_threshold: float = 0.01  # rad/s, RMS of the base rate about its window mean
    accel_threshold: float = 0.08  # m/s^2, SD of |specific force| in the window
    speed_threshold: float = 0.05  # m/s, GNSS horizontal speed across the window
    min_duration_s: float = 2.0


def _moving(x: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving mean and mean square of x (n, ...) over 2*half+1 samples (edges shrink)."""
    n = len(x)
    c1 = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    c2 = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x * x, axis=0)])
    i = np.arange(n)
    lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, n)
    cnt = (hi - lo).reshape((n,) + (1,) * (x.ndim - 1))
    return (c1[hi] - c1[lo]) / cnt, (c2[hi] - c2[lo]) / cnt


def intervals(mask: np.ndarray, t_ns: np.ndarray, min_duration_s: float) -> list[tuple[int, int]]:
    """(start_ns, end_ns) of the runs of True in ``mask`` lasting at least ``min_duration_s``."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return []
    d = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    out = []
    for a, b in zip(starts, ends):
        if (int(t_ns[b]) - int(t_ns[a])) >= min_duration_s * NS:
            out.append((int(t_ns[a]), int(t_ns[b])))
    return out


def detect_standstill(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, *,
                      encoder_rate: np.ndarray | None = None, axis_imu: np.ndarray | None = None,
                      gnss_t_ns: np.ndarray | None = None,
                      gnss_enu: np.ndarray | None = None,
                      options: StandstillOptions = StandstillOptions()) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(mask (n,) per IMU sample, intervals [(start_ns, end_ns)]) of standstill (module docstring).

    t_ns (n,) int64 IMU stamps; gyro (n, 3) rad/s and accel (n, 3) m/s^2 in imu axes; encoder_rate (n,)
    rad/s the head's rate at the IMU stamps (None: no rotating head); axis_imu (3,) the rotation axis in
    imu axes (default z); gnss_t_ns (m,) / gnss_enu (m, 3) m:
    antenna positions in the local frame (None: no GNSS test).
    """
    t = np.asarray(t_ns, dtype=np.int64)
    n = len(t)
    if n < 3:
        return np.zeros(n, dtype=bool), []
    dt = float(np.median(np.diff(t))) / NS
    half = max(1, int(round(0.5 * options.window_s / dt)))
    w = np.array(gyro, dtype=float)
    if encoder_rate is not None:
        axis = np.array([0.0, 0.0, 1.0]) if axis_imu is None else np.asarray(axis_imu, dtype=float)
        w -= np.asarray(encoder_rate, dtype=float)[:, None] * (axis / np.linalg.norm(axis))
    mean_w, ms_w = _moving(w, half)
    rate_rms = np.sqrt(np.maximum(np.sum(ms_w - mean_w**2, axis=1), 0.0))
    f = np.linalg.norm(np.asarray(accel, dtype=float), axis=1)
    mean_f, ms_f = _moving(f, half)
    f_sd = np.sqrt(np.maximum(ms_f - mean_f**2, 0.0))
    still = (rate_rms < options.rate_threshold) & (f_sd < options.accel_threshold)
    runs = intervals(still, t, options.min_duration_s)
    if gnss_t_ns is not None and gnss_enu is not None and len(gnss_t_ns) >= 2:
        gt = np.asarray(gnss_t_ns, dtype=np.int64)
        ge = np.asarray(gnss_enu, dtype=float)
        kept: list[tuple[int, int]] = []
        for a, b in runs:  # a few runs per drive
            i0, i1 = int(np.searchsorted(gt, a, "left")), int(np.searchsorted(gt, b, "right")) - 1
            if i1 <= i0 or (gt[i1] - gt[i0]) < 0.5 * (b - a):
                kept.append((a, b))  # the GNSS does not cover the run: the IMU decides
                continue
            speed = float(np.linalg.norm(ge[i1, :2] - ge[i0, :2])) / ((gt[i1] - gt[i0]) / NS)
            if speed < options.speed_threshold:
                kept.append((a, b))
        runs = kept
    mask = np.zeros(n, dtype=bool)
    for a, b in runs:
        mask[(t >= a) & (t <= b)] = True
    return mask, runs
