"""Standstill in the live smoother (``standstill.*``): a zero-velocity factor at keyframes where the
base stands still.

The test is the batch one (:mod:`kls_fusion.estimation.inertial.standstill`) on the trailing
``standstill.window_s`` of IMU samples: the RMS of the base's rate (the gyro less the head's rate
``theta_dot a`` from the encoder, about its window mean) below ``rate_threshold`` and the standard
deviation of the specific force in the base's axes (the head's tangential and centripetal
accelerations of the off-axis imu removed, then turned back by the head angle) below
``accel_threshold``, for at least ``min_duration_s``.  The samples are taken from the IMU buffer
at each keyframe and kept as per-keyframe sums, so the work per keyframe is one vectorized pass over
the new samples.  At standstill the factor is
:func:`~kls_fusion.live.factors.velocity_constraint_factor` with all three rows on the base origin
(``P = 0``): ``R_base_imu R_map_imu^T v + u = 0`` with u the imu's lever velocity about the axis,
1-sigma ``standstill.zupt_sigma`` per axis.  Without an encoder the head's rate is unknown and no
factor is added.
"""
from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.config import Config
from kls_fusion.geometry.head import rz
from kls_fusion.live.factors import velocity_constraint_factor
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import NS, ImuBuffer
from kls_fusion.live.vehicle_constraint import lever_velocity

if TYPE_CHECKING:
    import gtsam


class StandstillFactor:
    """Standstill test and zero-velocity factor at keyframes, from the head angle track ``head`` and
    the samples in ``buffer``; ``n_factors`` counts the factors made."""

    def __init__(self, cfg: Config, head: HeadAngleTrack, buffer: ImuBuffer) -> None:
        sc = cfg.standstill  # validated on config load (config._POSITIVE)
        self._head, self._buffer = head, buffer
        self.window_ns = int(round(sc.window_s * NS))
        self.min_ns = int(round(sc.min_duration_s * NS))
        self.rate_threshold, self.accel_threshold = float(sc.rate_threshold), float(sc.accel_threshold)
        self.sigmas = np.full(3, float(sc.zupt_sigma))
        self.axis = head.R_head_imu.T @ np.array([0.0, 0.0, 1.0])  # the rotation axis in imu axes
        self._chunks: deque[tuple[int, int, np.ndarray]] = deque()  # (first, last raw stamp, sums (13,))
        self._last_raw: int | None = None
        self._still_since: int | None = None
        self.n_factors = 0

    def _add_samples(self, t_raw_end: int, inv_scale: np.ndarray) -> None:
        """Sums of the buffer's samples after the last ones taken up to raw stamp t_raw_end."""
        t, g, a = self._buffer.view()
        lo = 0 if self._last_raw is None else int(np.searchsorted(t, self._last_raw, side="right"))
        hi = int(np.searchsorted(t, t_raw_end, side="right"))
        if hi - lo < 2:
            return
        t, g, a = t[lo:hi], g[lo:hi] * inv_scale, a[lo:hi]
        self._last_raw = int(t[-1])
        ts, angles = self._head._arrays(int(t[0]) - self._buffer.delay_ns)
        if len(ts) < 2:
            self._chunks.clear()
            return
        q = (t - self._buffer.delay_ns - ts[0]) * 1e-9
        tk = (ts - ts[0]) * 1e-9
        theta = np.interp(q, tk, angles)
        rate = np.interp(q, tk, np.gradient(angles, tk))
        accel = np.interp(q, tk, np.gradient(np.gradient(angles, tk), tk))
        w = g - rate[:, None] * self.axis
        axl = np.cross(self.axis, self._head.l_base_imu)
        f = a - accel[:, None] * axl - (rate**2)[:, None] * np.cross(self.axis, axl)
        f_base = np.einsum("nij,jk,nk->ni", rz(theta), self._head.R_head_imu, f)
        sums = np.concatenate([[len(t)], w.sum(0), (w * w).sum(0), f_base.sum(0), (f_base * f_base).sum(0)])
        self._chunks.append((int(t[0]), int(t[-1]), sums))

    def still(self, t_ns: int, inv_scale: np.ndarray) -> bool:
        """Whether the base has stood still up to physical t_ns for at least ``min_duration_s``."""
        t_raw = t_ns + self._buffer.delay_ns
        self._add_samples(t_raw, inv_scale)
        while self._chunks and self._chunks[0][1] < t_raw - self.window_ns:
            self._chunks.popleft()
        covered = bool(self._chunks) and self._chunks[0][0] <= t_raw - 0.8 * self.window_ns
        ok = False
        if covered:
            s = np.sum([c[2] for c in self._chunks], axis=0)
            n = s[0]
            rate_var = float(np.sum(s[4:7] / n - (s[1:4] / n) ** 2))
            f_var = float(np.sum(s[10:13] / n - (s[7:10] / n) ** 2))
            ok = rate_var < self.rate_threshold**2 and f_var < self.accel_threshold**2
        if not ok:
            self._still_since = None
            return False
        if self._still_since is None:
            self._still_since = t_ns
        return t_ns - self._still_since >= self.min_ns

    def factor(self, kx: int, kv: int, t_ns: int, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
               inv_scale: np.ndarray, w_ie: np.ndarray) -> gtsam.CustomFactor | None:
        """The zero-velocity factor on keys (kx, kv) at physical t_ns for the predicted ``nav``
        (gtsam.NavState) and ``bias``; None when the base moves or the encoder angle is unknown."""
        if not self.still(t_ns, inv_scale):
            return None
        enc = self._head.angle_rate_at(t_ns)
        g = self._buffer.raw_gyro_at(t_ns)
        if enc is None or g is None:
            return None
        ang, theta_dot = enc
        R_bi = self._head.R_base_imu(ang)
        omega = g * inv_scale - bias.gyroscope() - nav.attitude().matrix().T @ w_ie
        u = lever_velocity(R_bi, omega, theta_dot, np.zeros(3), self._head.l_base_imu)
        self.n_factors += 1
        return velocity_constraint_factor((kx, kv), R_bi, u, (0, 1, 2), self.sigmas)
