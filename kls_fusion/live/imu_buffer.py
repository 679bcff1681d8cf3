"""The live engine's raw IMU samples and their integration into GTSAM preintegration.

:class:`ImuBuffer` keeps the raw samples (stamp int64 ns, gyro rad/s, specific force m/s^2,
imu axes) sorted by stamp in growable arrays: O(1) append, out-of-order insert, prune by
index.  Samples stay raw; the IMU delay (physical time = stamp - delay) and the gyro scale
correction are applied when they are read, so a changed delay estimate needs no rewrite.

:meth:`ImuBuffer.integrate` feeds a physical-time interval to a
``PreintegratedCombinedMeasurements`` with the trapezoid rule in the map frame
(:func:`trapezoid_accel`), the interval's ends linearly interpolated; :class:`ImuNoise` and
:func:`combined_params` build the preintegration parameters from the configured Allan
parameters (docs/live_engine.md, "Model"; MATH.md, "IMU measurement model").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.config import Config, ImuConfig

NS = 1_000_000_000


def trapezoid_accel(a0: np.ndarray, a1: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Specific force to hand GTSAM for an interval whose end samples are a0, a1 (..., 3).

    GTSAM applies an interval's acceleration in the body frame at its *start*; the body
    turns by ``phi`` (the gyro increment, ..., 3) over the interval, 6.5 mrad per 400 Hz
    sample on the rotating head.  Averaging a0 and a1 as they are (two different frames)
    biases the integration by (dt/2) omega x a: 0.36 m after 30 s of dead reckoning on a
    head turning at 150 deg/s (measured).  Here a1 is rotated into the start frame first,
    Exp(phi) a1 (second order), which makes it the trapezoid rule in the map frame
    (0.6 mm after 30 s on noise-free data).
    """
    if np.ndim(a1) == 1:  # the per-sample path: plain floats beat np.cross 5x on 3-vectors
        p0, p1, p2 = phi.tolist()
        x, y, z = a1.tolist()
        c0, c1, c2 = p1 * z - p2 * y, p2 * x - p0 * z, p0 * y - p1 * x
        d0, d1, d2 = p1 * c2 - p2 * c1, p2 * c0 - p0 * c2, p0 * c1 - p1 * c0
        out: np.ndarray = 0.5 * (a0 + np.array([x + c0 + 0.5 * d0, y + c1 + 0.5 * d1, z + c2 + 0.5 * d2]))
        return out
    c = np.cross(phi, a1)
    res: np.ndarray = 0.5 * (a0 + a1 + c + 0.5 * np.cross(phi, c))
    return res


@dataclass(frozen=True)
class ImuNoise:
    """Preintegration noise (covariances, 3 x 3 each): white noise of the accelerometer
    ((m/s^2)^2 s) and gyro ((rad/s)^2 s), bias random walks, from ``imu.*`` scaled by
    ``live.noise_inflation`` and ``live.bias_random_walk_factor``."""

    acc: np.ndarray
    gyr: np.ndarray
    bias_acc: np.ndarray
    bias_gyr: np.ndarray

    @classmethod
    def from_config(cls, cfg: Config) -> ImuNoise:
        imu, live = cfg.imu, cfg.live
        k, f = live.noise_inflation, live.bias_random_walk_factor
        return cls(acc=(k * imu.accel.noise_density) ** 2 * np.eye(3), gyr=(k * imu.gyro.noise_density) ** 2 * np.eye(3),
                   bias_acc=(f * imu.accel.bias_random_walk) ** 2 * np.eye(3),
                   bias_gyr=(f * imu.gyro.bias_random_walk) ** 2 * np.eye(3))


def combined_params(gtsam: Any, gravity: np.ndarray, noise: ImuNoise, omega_coriolis: np.ndarray | None = None) -> Any:
    """``gtsam.PreintegrationCombinedParams`` with gravity (3,) m/s^2 map, ``noise`` and the
    Earth rate (3,) rad/s map as ``omegaCoriolis`` (None: no Coriolis terms)."""
    prm = gtsam.PreintegrationCombinedParams(gravity)
    prm.setAccelerometerCovariance(noise.acc)
    prm.setGyroscopeCovariance(noise.gyr)
    prm.setIntegrationCovariance(1e-8 * np.eye(3))
    prm.setBiasAccCovariance(noise.bias_acc)
    prm.setBiasOmegaCovariance(noise.bias_gyr)
    if omega_coriolis is not None:
        prm.setOmegaCoriolis(omega_coriolis)
    return prm


class ImuBuffer:
    """Raw IMU samples sorted by stamp in growable arrays; O(1) append, prune by index.

    ``t`` (n,) int64 ns raw stamps, ``g`` (n, 3) rad/s, ``a`` (n, 3) m/s^2, valid in
    ``[lo, hi)``; ``floor`` is the stamp of the newest sample pruned so far.  The reading
    model: physical time = stamp - ``delay_ns``; corrected gyro = gyro * ``inv_scale`` (3,)
    (the fixed prior scale, 1 / (1 + ppm 1e-6) per axis).
    """

    def __init__(self, delay_ns: int = 0, inv_scale: np.ndarray | None = None, capacity: int = 4096) -> None:
        self.delay_ns = delay_ns
        self.inv_scale = np.ones(3) if inv_scale is None else np.asarray(inv_scale, dtype=float)
        self._capacity = capacity
        self.clear()

    @classmethod
    def from_config(cls, imu: ImuConfig) -> ImuBuffer:
        """The buffer of the timing model physical = stamp - ``imu.delay_s``, gyro corrected =
        gyro / (1 + ``imu.gyro.scale_prior_ppm`` (3 axes, else none))."""
        given = list(imu.gyro.scale_prior_ppm or [])
        prior_ppm = np.asarray(given, dtype=float) if len(given) == 3 else np.zeros(3)
        return cls(int(round(imu.delay_s * NS)), 1.0 / (1.0 + prior_ppm * 1e-6))

    def clear(self) -> None:
        """Forget every sample (the arrays are new: views handed out stay valid)."""
        capacity = self._capacity
        self.t = np.empty(capacity, dtype=np.int64)
        self.g = np.empty((capacity, 3))
        self.a = np.empty((capacity, 3))
        self.lo = 0
        self.hi = 0
        self.floor = -(2**62)

    def __len__(self) -> int:
        return self.hi - self.lo

    def _room(self) -> None:
        if self.hi < self.t.shape[0]:
            return
        n = self.hi - self.lo
        cap = max(2 * n, 4096) if n > self.t.shape[0] // 2 else self.t.shape[0]
        t, g, a = np.empty(cap, dtype=np.int64), np.empty((cap, 3)), np.empty((cap, 3))
        t[:n], g[:n], a[:n] = self.t[self.lo:self.hi], self.g[self.lo:self.hi], self.a[self.lo:self.hi]
        self.t, self.g, self.a, self.lo, self.hi = t, g, a, 0, n

    def append(self, t: int, g: np.ndarray, a: np.ndarray) -> None:
        self._room()
        self.t[self.hi] = t
        self.g[self.hi] = g
        self.a[self.hi] = a
        self.hi += 1

    def insert(self, t: int, g: np.ndarray, a: np.ndarray) -> bool:
        """Insert out of order; False if a sample with this stamp exists."""
        ts = self.t[self.lo:self.hi]
        i = int(np.searchsorted(ts, t))
        if i < ts.shape[0] and ts[i] == t:
            return False
        self._room()
        j = self.lo + i
        self.t[j + 1:self.hi + 1] = self.t[j:self.hi].copy()
        self.g[j + 1:self.hi + 1] = self.g[j:self.hi].copy()
        self.a[j + 1:self.hi + 1] = self.a[j:self.hi].copy()
        self.t[j], self.g[j], self.a[j] = t, g, a
        self.hi += 1
        return True

    def last_t(self) -> int:
        return int(self.t[self.hi - 1])

    def last_gyro(self) -> np.ndarray | None:
        """The newest sample's raw gyro (3,) rad/s, None when empty."""
        return self.g[self.hi - 1] if self.hi > self.lo else None

    def view(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.t[self.lo:self.hi], self.g[self.lo:self.hi], self.a[self.lo:self.hi]

    def prune_before(self, t_raw: int) -> None:
        """Drop samples older than the last one at or before ``t_raw``."""
        ts = self.t[self.lo:self.hi]
        i = int(np.searchsorted(ts, t_raw, side="right")) - 1
        if i > 0:
            self.floor = int(ts[i - 1])
            self.lo += i
        if self.lo == self.hi:
            self.lo = self.hi = 0

    def integrate(self, pim: Any, t0: int, t1: int, inv_scale: np.ndarray | None = None) -> float:
        """Integrate corrected IMU over physical [t0, t1] ns into ``pim`` (trapezoid rule).

        ``inv_scale`` (3,) multiplies the gyro (default: the fixed prior correction).  The
        interval's ends are linear interpolations of the samples around them.  Returns the
        mean corrected gyro z rate (rad/s) over the interval.
        """
        if t1 <= t0:
            return 0.0
        inv = self.inv_scale if inv_scale is None else inv_scale
        traw, graw, araw = self.view()
        tp = traw - self.delay_ns
        n = tp.shape[0]
        i0 = int(np.searchsorted(tp, t0, side="right"))
        i1 = int(np.searchsorted(tp, t1, side="left"))
        knots = np.concatenate([[t0], tp[i0:i1], [t1]]).astype(np.int64)
        lo = max(i0 - 1, 0)
        hi = min(i1 + 1, n)
        ts = tp[lo:hi].astype(float)
        gs = graw[lo:hi] * inv
        acs = araw[lo:hi]
        kf = knots.astype(float)
        if ts.shape[0] == 1:
            gk = np.repeat(gs, kf.shape[0], axis=0)
            ak = np.repeat(acs, kf.shape[0], axis=0)
        else:
            gk = np.stack([np.interp(kf, ts, gs[:, j]) for j in range(3)], axis=1)
            ak = np.stack([np.interp(kf, ts, acs[:, j]) for j in range(3)], axis=1)
        gm = 0.5 * (gk[1:] + gk[:-1])
        dts = np.diff(knots) / NS
        am = trapezoid_accel(ak[:-1], ak[1:], gm * dts[:, None])
        integrate = pim.integrateMeasurement
        for j in range(dts.shape[0]):
            if dts[j] > 0:
                integrate(am[j], gm[j], float(dts[j]))
        total = float(dts.sum())
        return float(np.dot(gm[:, 2], dts) / total) if total > 0 else 0.0

    def measurement_at(self, t: int, inv_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(specific force (3,), gyro (3,) times ``inv_scale``) at physical t ns, linear between samples."""
        traw, graw, araw = self.view()
        tp = (traw - self.delay_ns).astype(float)
        gs = graw * inv_scale
        if tp.shape[0] == 1:
            return araw[0].copy(), gs[0].copy()
        return (np.array([np.interp(t, tp, araw[:, j]) for j in range(3)]),
                np.array([np.interp(t, tp, gs[:, j]) for j in range(3)]))

    def raw_gyro_at(self, t_ns: int) -> np.ndarray | None:
        """Raw gyro (3,) rad/s at physical t ns, linear (extrapolated past the ends); None
        with fewer than two samples."""
        t_raw = t_ns + self.delay_ns
        traw, graw, _ = self.view()
        if traw.shape[0] < 2:
            return None
        j = min(max(int(np.searchsorted(traw, t_raw)), 1), traw.shape[0] - 1)
        w = (t_raw - traw[j - 1]) / max(int(traw[j] - traw[j - 1]), 1)
        out: np.ndarray = graw[j - 1] + w * (graw[j] - graw[j - 1])
        return out
