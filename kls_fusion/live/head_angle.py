"""The head angle track: the encoder's angle of the rotating head, unwrapped, against time.

Model: the angle is piecewise linear between encoder samples (physical time, int64 ns) and
extrapolated linearly for at most 0.1 s past the newest one; the rate is the central
difference of that line over +-10 ms.  Samples that wrap at +-pi are unwrapped by the
shortest step; stamps that do not increase are ignored.  The track holds head angles
(``encoder_sense`` times the reading); the rotation of the head is the head model's
(:class:`kls_fusion.geometry.head.HeadModel`): R_base_imu = Rz(angle + encoder_offset) R_head_imu,
the imu tilted against the rotation axis by ``extrinsics.axis_tilt_deg`` (DESIGN.md, "Frames and
conventions"; docs/live_engine.md, "Vehicle motion constraints").
"""
from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.head import HeadModel

NS = 1_000_000_000
MAX_EXTRAPOLATION_NS = NS // 10


class HeadAngleTrack:
    """Unwrapped head angles (rad; encoder readings times the sense) at physical stamps (int64 ns),
    the newest ``maxlen``; the head model (offset, tilt, ``l_base_imu``: the imu origin from the base
    origin on the head's axis, imu axes) relates the imu to base_link."""

    def __init__(self, offset: float = 0.0, l_base_imu: np.ndarray | None = None, maxlen: int = 4096, *,
                 sense: int = 1, R_head_imu: np.ndarray | None = None) -> None:
        self.offset = offset
        self.sense = 1 if sense >= 0 else -1
        self.R_head_imu = np.eye(3) if R_head_imu is None else np.asarray(R_head_imu, dtype=float)
        self.l_base_imu = np.zeros(3) if l_base_imu is None else np.asarray(l_base_imu, dtype=float)
        tilt = so3.log(self.R_head_imu)
        if abs(float(tilt[2])) > 1e-9:
            raise ValueError("R_head_imu must be a tilt (a rotation about a horizontal axis of the head)")
        self.head = HeadModel(tilt=tilt[:2], encoder_offset=offset, encoder_sense=self.sense, l_base_imu=self.l_base_imu)
        self._t: deque[int] = deque(maxlen=maxlen)
        self._a: deque[float] = deque(maxlen=maxlen)
        self._unwrapped = 0.0
        self._last: float | None = None

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        self._t.clear()
        self._a.clear()
        self._last = None

    def add(self, t_ns: int, angle: float) -> bool:
        """One encoder sample (rad, may wrap at +-pi); False (ignored) unless newer than the last."""
        if self._t and t_ns <= self._t[-1]:
            return False
        angle = self.sense * angle
        if self._last is not None:
            self._unwrapped += (angle - self._last + math.pi) % (2.0 * math.pi) - math.pi
        else:
            self._unwrapped = angle
        self._last = angle
        self._t.append(t_ns)
        self._a.append(self._unwrapped)
        return True

    def angle_at(self, t_ns: int) -> float | None:
        """Unwrapped angle (rad) at physical t (linear, extrapolated <= 0.1 s); None outside."""
        if len(self._t) < 2:
            return None
        t1, t0 = self._t[-1], self._t[-2]
        if t_ns >= t1:
            if t_ns - t1 > MAX_EXTRAPOLATION_NS:
                return None
            a1, a0 = self._a[-1], self._a[-2]
            return a1 + (a1 - a0) * (t_ns - t1) / max(t1 - t0, 1)
        ts, angles = self._arrays(t_ns)
        if t_ns < ts[0]:
            return None
        return float(np.interp(t_ns, ts, angles))

    def R_base_imu(self, angle: float) -> np.ndarray:
        """R_base_imu (3, 3) at the head angle (rad): Rz(angle + offset) R_head_imu (the head model's)."""
        out: np.ndarray = self.head.R_base_imu_at_angle(np.array([angle + self.offset]))[0]
        return out

    def base_pose(self, t_ns: int, p_map_imu: np.ndarray, R_map_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_map_base (3,), R_map_base (3, 3)) of the imu pose at physical t_ns, or None without
        an angle then: p_map_base = p_map_imu - R_map_imu l_base_imu, R_map_base =
        R_map_imu R_base_imu^T (the simulator's convention, truth/calibration.yaml)."""
        ang = self.angle_at(t_ns)
        if ang is None:
            return None
        return p_map_imu - R_map_imu @ self.l_base_imu, R_map_imu @ self.R_base_imu(ang).T

    def angle_rate_at(self, t_ns: int, half_ns: int = NS // 100) -> tuple[float, float] | None:
        """(angle rad, rate rad/s) at physical t: the angle as :meth:`angle_at` (linear,
        extrapolated <= 0.1 s), the rate as the central difference over +-half_ns."""
        if len(self._t) < 2 or t_ns - half_ns < self._t[0] or t_ns - self._t[-1] > MAX_EXTRAPOLATION_NS:
            return None
        ts, angles = self._arrays(t_ns - half_ns)
        n = ts.shape[0]
        qs = (t_ns - half_ns, t_ns, t_ns + half_ns)
        out = []
        for q, i in zip(qs, np.searchsorted(ts, qs, side="right").tolist()):
            i = min(max(i, 1), n - 1)  # segment [i - 1, i]; past the newest sample, extrapolated
            t0, t1, a0, a1 = int(ts[i - 1]), int(ts[i]), float(angles[i - 1]), float(angles[i])
            out.append(a0 + (a1 - a0) * (q - t0) / max(t1 - t0, 1))
        return out[1], (out[2] - out[0]) / (2.0 * half_ns / NS)

    def _arrays(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, unwrapped angles) of the stored samples, the newest 256 when they reach
        back before t_ns (the usual case: keyframes trail the newest input by < 0.5 s)."""
        n = len(self._t)
        if n > 256 and self._t[-256] < t_ns:
            ts = np.fromiter(itertools.islice(reversed(self._t), 256), dtype=np.int64, count=256)[::-1]
            angles = np.fromiter(itertools.islice(reversed(self._a), 256), dtype=float, count=256)[::-1]
            return ts, angles
        return np.fromiter(self._t, dtype=np.int64, count=n), np.fromiter(self._a, dtype=float, count=n)
