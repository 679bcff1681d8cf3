"""Standstill detection from the IMU, the encoder and the GNSS: the intervals a vehicle stood still.

While the vehicle stands the head may keep turning, so the IMU alone does not rest: the rate test
uses the gyro with the head's rotation removed, ``omega - encoder_rate * a`` with ``a`` the rotation
axis in imu axes (fitted to the gyro with the encoder's lag over the run, so an uncalibrated axis
tilt or IMU delay does not show up at the head's reversals), whose norm is the base's rate; the specific force has the
head's tangential and centripetal accelerations of the off-axis imu removed.  Per window of ``window_s`` (moving, on the IMU's grid):

* rate: RMS of that rate about its window mean below ``rate_threshold`` (rad/s) -- a standing
  vehicle's engine vibration is small and zero-mean, a moving one's turns and bumps are not;
* specific force: the window's standard deviation of f in the base's axes (turned back by the
  encoder angle; of |f| without the encoder) below ``accel_threshold`` (m/s^2): a standing
  vehicle's is constant, a braking one's is not.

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

from kls_fusion.config import Config
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.lidar.scan_angle import head_angle_at
from kls_fusion.types import FrameAngles, ImuSamples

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


def fit_head_rate(gyro: np.ndarray, encoder_rate: np.ndarray, encoder_accel: np.ndarray,
                  rows: np.ndarray) -> np.ndarray | None:
    """(n, 3) the head's rate in imu axes, ``encoder_rate a + encoder_accel c``, fitted by least squares
    to gyro (n, 3) rad/s over the samples ``rows`` (n,) bool (about the standstills, where the gyro sees
    the head alone): ``a`` the rotation axis in imu axes (an uncalibrated axis tilt), ``c`` the encoder's
    lag behind the gyro times the axis (a few ms of IMU delay leave ``delay * encoder_accel`` at every
    reversal).  None with fewer than 100 rows or no head rate in them."""
    A = np.column_stack([encoder_rate, encoder_accel, np.ones(len(encoder_rate))])
    if np.count_nonzero(rows) < 100 or float(np.mean(A[rows, 0] ** 2)) < 1e-6:
        return None
    cols = [0, 1] if float(np.ptp(A[rows, 1])) > 0.1 else [0]  # the lag only with reversals in the rows
    # with a constant (the gyro's bias, left out of the head's rate): a head turning more one way than
    # the other would otherwise take part of the bias into the axis
    coef, *_ = np.linalg.lstsq(A[rows][:, cols + [2]], np.asarray(gyro, dtype=float)[rows], rcond=None)
    out: np.ndarray = A[:, cols] @ coef[:-1]
    return out


def _about(axis: np.ndarray, angle: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v (n, 3) turned about the unit axis (3,) by angle (n,) rad (Rodrigues)."""
    th = np.asarray(angle, dtype=float)[:, None]
    out: np.ndarray = v * np.cos(th) + np.cross(axis, v) * np.sin(th) + np.outer(v @ axis, axis) * (1.0 - np.cos(th))
    return out


def _imu_fixed_accel(f_imu: np.ndarray, angle: np.ndarray, axis: np.ndarray, runs: list[np.ndarray]) -> np.ndarray:
    """(3,) m/s^2: the part of the specific force fixed in imu axes (the accelerometer's bias) over the
    standstill samples ``runs`` (index arrays): turned into the base's axes it circles with the head
    about each run's constant gravity, ``f_base = g_run + Rot(angle) b``; least squares with each
    run's mean removed."""
    rows, rhs = [], []
    eye = np.eye(3)
    for idx in runs:
        if len(idx) < 10:
            continue
        Mi = np.stack([_about(axis, angle[idx], np.broadcast_to(eye[c], (len(idx), 3))) for c in range(3)], axis=2)
        fb = _about(axis, angle[idx], f_imu[idx])
        rows.append((Mi - Mi.mean(axis=0)).reshape(-1, 3))
        rhs.append((fb - fb.mean(axis=0)).reshape(-1))
    if not rows:
        return np.zeros(3)
    b, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    out: np.ndarray = b
    return out


def _still(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, encoder_rate: np.ndarray | None,
           head_rate: np.ndarray | None, l_base_imu: np.ndarray | None, encoder_angle: np.ndarray | None,
           half: int, options: StandstillOptions,
           accel_bias: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(still (n,) bool per sample, the axis (3,), the specific force (n, 3) less the head's lever
    accelerations and ``accel_bias``, imu axes): the rate and specific-force tests of
    :func:`detect_standstill`; head_rate (3,) the axis or (n, 3) the head's rate in imu axes."""
    w = np.array(gyro, dtype=float)
    f3 = np.array(accel, dtype=float)
    if accel_bias is not None:
        f3 -= accel_bias
    axis = np.array([0.0, 0.0, 1.0])
    if encoder_rate is not None:
        rate = np.asarray(encoder_rate, dtype=float)
        head = rate[:, None] * axis if head_rate is None else np.asarray(head_rate, dtype=float)
        if head.ndim == 1:
            axis, head = head / np.linalg.norm(head), rate[:, None] * head
        else:
            big = int(np.argmax(np.abs(rate)))
            axis = np.sign(rate[big]) * head[big] / np.linalg.norm(head[big])  # along +rate
        w -= head
        if l_base_imu is not None:
            acc = np.gradient(rate, (t - t[0]) * 1e-9)
            axl = np.cross(axis, np.asarray(l_base_imu, dtype=float))
            f3 -= acc[:, None] * axl + (rate**2)[:, None] * np.cross(axis, axl)
    mean_w, ms_w = _moving(w, half)
    rate_rms = np.sqrt(np.maximum(np.sum(ms_w - mean_w**2, axis=1), 0.0))
    if encoder_rate is not None and encoder_angle is not None:
        mean_f, ms_f = _moving(_about(axis, encoder_angle, f3), half)
        f_sd = np.sqrt(np.maximum(np.sum(ms_f - mean_f**2, axis=1), 0.0))
    else:
        f = np.linalg.norm(f3, axis=1)
        mean_f, ms_f = _moving(f, half)
        f_sd = np.sqrt(np.maximum(ms_f - mean_f**2, 0.0))
    still: np.ndarray = (rate_rms < options.rate_threshold) & (f_sd < options.accel_threshold)
    return still, axis, f3


def detect_standstill(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, *,
                      encoder_rate: np.ndarray | None = None, axis_imu: np.ndarray | None = None,
                      l_base_imu: np.ndarray | None = None, encoder_angle: np.ndarray | None = None,
                      gnss_t_ns: np.ndarray | None = None,
                      gnss_enu: np.ndarray | None = None, gnss_radius_m: float = 0.0,
                      options: StandstillOptions = StandstillOptions()) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(mask (n,) per IMU sample, intervals [(start_ns, end_ns)]) of standstill (module docstring).

    t_ns (n,) int64 IMU stamps; gyro (n, 3) rad/s and accel (n, 3) m/s^2 in imu axes; encoder_rate (n,)
    rad/s the head's rate at the IMU stamps (None: no rotating head); axis_imu (3,) the rotation axis in
    imu axes (None: imu z, then fitted with the encoder's lag to the gyro about the standstills found,
    :func:`fit_head_rate`, and the tests repeated); l_base_imu (3,) m the imu origin from the axis (imu axes): the head's
    tangential and centripetal accelerations of the imu, ``(theta_ddot a + theta_dot^2 a x) (a x l)``,
    are removed from the specific force (None: none); encoder_angle (n,) rad the head's angle
    (``sense * encoder``, unwrapped): the specific force is turned into the base's axes (about the
    axis), where a standing vehicle's is constant and a braking one's is not (None: |f| only); gnss_t_ns (m,) / gnss_enu (m, 3) m:
    antenna positions in the local frame (None: no GNSS test); gnss_radius_m: the antenna's distance
    from the rotation axis (m): a standing antenna on the turning head moves by up to twice that.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    n = len(t)
    if n < 3:
        return np.zeros(n, dtype=bool), []
    dt = float(np.median(np.diff(t))) / NS
    half = max(1, int(round(0.5 * options.window_s / dt)))
    # first pass on |f| (blind to braking, but not to the accelerometer's bias turning with the head)
    still, axis, f3 = _still(t, gyro, accel, encoder_rate, axis_imu, l_base_imu, None, half, options)
    head: np.ndarray | None = axis_imu
    if encoder_rate is not None and axis_imu is None:
        # the axis and the encoder's lag from the gyro about the first pass's standstills
        near = _moving(still.astype(float), 4 * half)[0] > 0.0
        rate = np.asarray(encoder_rate, dtype=float)
        head = fit_head_rate(gyro, rate, np.gradient(rate, (t - t[0]) * 1e-9), near)
        if head is not None:
            still, axis, f3 = _still(t, gyro, accel, encoder_rate, head, l_base_imu, None, half, options)
    if encoder_rate is not None and encoder_angle is not None:
        # then in the base's axes, the accelerometer's bias (fixed in imu axes) estimated at the standstills
        d = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
        runs_idx = [np.arange(a, b) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]
        bias = _imu_fixed_accel(f3, np.asarray(encoder_angle, dtype=float), axis, runs_idx)
        still, axis, _ = _still(t, gyro, accel, encoder_rate, head, l_base_imu, encoder_angle, half, options, bias)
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
            moved = max(float(np.linalg.norm(ge[i1, :2] - ge[i0, :2])) - 2.0 * gnss_radius_m, 0.0)
            speed = moved / ((gt[i1] - gt[i0]) / NS)
            if speed < options.speed_threshold:
                kept.append((a, b))
        runs = kept
    mask = np.zeros(n, dtype=bool)
    for a, b in runs:
        mask[(t >= a) & (t <= b)] = True
    return mask, runs


def encoder_rate_at(frame_angles: FrameAngles, t_ns: np.ndarray) -> np.ndarray:
    """(n,) rad/s: the encoder's rate (central differences of the unwrapped readings, linearly
    interpolated) at t_ns (n,) int64; zeros with fewer than two readings."""
    t = np.asarray(frame_angles.t_ns, dtype=np.int64)
    if len(t) < 2:
        return np.zeros(len(t_ns))
    ts = (t - t[0]) * 1e-9
    rate = np.gradient(np.unwrap(np.asarray(frame_angles.angle, dtype=float)), ts)
    out: np.ndarray = np.interp((np.asarray(t_ns, dtype=np.int64) - t[0]) * 1e-9, ts, rate)
    return out


@dataclass(frozen=True)
class Standstill:
    """Standstill intervals of a run: ``intervals`` [(start_ns, end_ns)] on the IMU clock (stamps),
    trimmed by ``standstill.margin_s`` at each end; ``encoder`` whether the head's rate was removed."""

    intervals: tuple[tuple[int, int], ...]
    encoder: bool

    def report(self) -> dict[str, object]:
        """The report section: intervals (start ns, length s) and the total time at standstill."""
        return {"intervals": [{"t_start_ns": a, "length_s": (b - a) / NS} for a, b in self.intervals],
                "total_s": sum(b - a for a, b in self.intervals) / NS, "encoder_rate_removed": self.encoder}

    def covering(self, t_ns: np.ndarray) -> np.ndarray:
        """(n,) bool: which of t_ns (n,) int64 lie inside an interval."""
        t = np.asarray(t_ns, dtype=np.int64)
        out = np.zeros(t.shape, dtype=bool)
        for a, b in self.intervals:  # a few intervals per run
            out |= (t >= a) & (t <= b)
        return out


def standstill_intervals(imu: ImuSamples, frame_angles: FrameAngles | None, epochs: GnssEpochs | None,
                         cfg: Config) -> Standstill:
    """The run's standstill intervals (module docstring) under the ``standstill.*`` keys: IMU samples
    (imu axes), the encoder (None: no rotating head), the GNSS epochs (antenna in map; None or empty:
    no GNSS test)."""
    sc = cfg.standstill
    opts = StandstillOptions(window_s=sc.window_s, rate_threshold=sc.rate_threshold,
                             accel_threshold=sc.accel_threshold, speed_threshold=sc.speed_threshold,
                             min_duration_s=sc.min_duration_s)
    ext = cfg.extrinsics
    sense = -1.0 if int(ext.encoder_sense) < 0 else 1.0
    rate = angle = None
    if frame_angles is not None and len(frame_angles) > 1:
        t_phys = np.asarray(imu.t_ns, dtype=np.int64) - np.int64(round(cfg.imu.delay_s * NS))
        rate = sense * encoder_rate_at(frame_angles, t_phys)
        angle = sense * head_angle_at(frame_angles, t_phys)
    gt = ge = None
    if epochs is not None and len(epochs):
        use = np.asarray(epochs.keep, dtype=bool) & (np.asarray(epochs.weight, dtype=float) > 0)
        order = np.argsort(epochs.t_ns[use], kind="stable")
        gt, ge = epochs.t_ns[use][order], epochs.enu[use][order]
    _, runs = detect_standstill(imu.t_ns, imu.gyro, imu.accel, encoder_rate=rate, axis_imu=None,
                                l_base_imu=np.asarray(ext.l_base_imu, dtype=float), encoder_angle=angle, gnss_t_ns=gt, gnss_enu=ge, options=opts,
                                gnss_radius_m=float(np.hypot(ext.l_gnss[0], ext.l_gnss[1])) if rate is not None else 0.0)
    margin = int(round(sc.margin_s * NS))
    trimmed = tuple((a + margin, b - margin) for a, b in runs if b - a > 2 * margin)
    return Standstill(trimmed, rate is not None)


def base_rate_at_nodes(imu: ImuSamples, frame_angles: FrameAngles, standstill: Standstill, nodes: np.ndarray,
                       cfg: Config) -> tuple[np.ndarray, np.ndarray] | None:
    """(mean (K, 3) rad/s, its variance (K, 3)) of the gyro less the head's rate over
    ``standstill.window_s`` about each IMU sample index in ``nodes`` (K,): at standstill the base does
    not turn, so this is the gyro's bias.  The head's rate ``encoder_rate a + encoder_accel c``
    (:func:`fit_head_rate`) is fitted to the gyro inside the standstill intervals, which absorbs the
    axis tilt, the gyro's scale about the axis and the encoder's lag; the variance is the window's
    white noise (``imu.gyro.noise_density``) over its samples.  None without a usable fit."""
    t = np.asarray(imu.t_ns, dtype=np.int64)
    t_phys = t - np.int64(round(cfg.imu.delay_s * NS))
    sense = -1.0 if int(cfg.extrinsics.encoder_sense) < 0 else 1.0
    rate = sense * encoder_rate_at(frame_angles, t_phys)
    head = fit_head_rate(imu.gyro, rate, np.gradient(rate, (t - t[0]) * 1e-9), standstill.covering(t))
    if head is None:
        return None
    dt = float(np.median(np.diff(t))) / NS
    half = max(1, int(round(0.5 * cfg.standstill.window_s / dt)))
    mean, _ = _moving(np.asarray(imu.gyro, dtype=float) - head, half)
    lo, hi = np.maximum(nodes - half, 0), np.minimum(nodes + half + 1, len(t))
    var = (cfg.imu.gyro.noise_density**2 / dt) / (hi - lo)
    return mean[nodes], np.repeat(var[:, None], 3, axis=1)
