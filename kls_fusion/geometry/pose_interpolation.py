"""Pose interpolation on a dense pose grid: position linearly, rotation along the geodesic (slerp).

The grid is a :class:`~kls_fusion.types.PoseSamples` (the estimator samples its spline at ~1 kHz,
the simulator's truth at >= 200 Hz).  Rotation ``R(s) = R_k Exp(s phi_k)`` with
``phi_k = Log(R_k^T R_k+1)`` and ``s`` the fraction of the interval.  The fast path evaluates
``Exp(s phi) y = y + a(s) phi x y + b(s) phi x (phi x y)`` with ``a = sin(s th)/th`` and
``b = (1 - cos(s th))/th^2`` as Taylor series to (s th)^4, whose truncation error is below
``th^7/5040`` (grids with intervals above 0.02 rad use the closed form), i.e. it is slerp to
double precision.  Times are int64 ns; interval fractions come from int64 differences
(MATH.md "Time").  Work is chunked (``CHUNK`` points) over a small thread pool: numpy releases
the GIL in its element-wise kernels.
"""
from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import numpy as np

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.geometry import so3
from kls_fusion.types import PoseSamples


class Mount(Protocol):
    """A rigid mount on the imu frame, ``x_imu = M_imu_scanner x + l_imu_scanner``
    (:class:`kls_fusion.lidar.georeference.ScannerMount`)."""

    @property
    def M_imu_scanner(self) -> np.ndarray: ...

    @property
    def l_imu_scanner(self) -> np.ndarray: ...

    @property
    def is_identity(self) -> bool: ...

CHUNK = 1 << 14  # points per work item: the ~20 temporaries stay in L2
_SERIES_MAX_ANGLE = 0.02  # rad per grid interval; below it the Taylor form errs < 3e-16 rad
OUT_OF_RANGE = ("raise", "clamp", "nan")


def _cross(ax: np.ndarray, ay: np.ndarray, az: np.ndarray, bx: np.ndarray, by: np.ndarray, bz: np.ndarray):  # type: ignore[no-untyped-def]
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


class PoseInterpolator:
    """Pose of ``imu`` in ``map`` at any time inside a dense, strictly increasing PoseSamples grid.

    Args:
        poses: the grid (>= 2 samples, strictly increasing t_ns, unit quaternions xyzw imu -> map).
        out_of_range: what to do with query times outside [t_first, t_last]: ``"raise"``
            (:class:`DataError` naming the first offending time), ``"clamp"`` to the end
            pose, or ``"nan"``.
        tolerance_ns: query times up to this far outside the grid are clamped silently.
        workers: threads for the point transforms (default: min(2, cpu count)).
    """

    def __init__(
        self,
        poses: PoseSamples,
        *,
        out_of_range: str = "raise",
        tolerance_ns: int = 0,
        workers: int | None = None,
    ) -> None:
        if out_of_range not in OUT_OF_RANGE:
            raise ConfigError(f"out_of_range must be one of {', '.join(OUT_OF_RANGE)}, got {out_of_range!r}")
        t = np.asarray(poses.t_ns, dtype=np.int64)
        if t.shape[0] < 2:
            raise DataError(f"trajectory has {t.shape[0]} pose samples; georeferencing needs at least 2")
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.flatnonzero(dt <= 0)[0])
            raise DataError(f"trajectory times are not strictly increasing at t_ns={int(t[k + 1])} (sample {k + 1})")
        q = np.asarray(poses.q, dtype=float)
        qn = np.linalg.norm(q, axis=1)
        if not np.all(np.isfinite(qn)) or np.any(np.abs(qn - 1.0) > 1e-6):
            k = int(np.flatnonzero(~(np.abs(qn - 1.0) <= 1e-6))[0])
            raise DataError(f"trajectory quaternion at t_ns={int(t[k])} is not unit (norm {qn[k]!r})")
        self.poses = poses
        self.t_ns = t
        self.t0_ns = int(t[0])
        self.t_end_ns = int(t[-1])
        self.out_of_range = out_of_range
        self.tolerance_ns = int(tolerance_ns)
        self.workers = max(1, min(2, os.cpu_count() or 1)) if workers is None else max(1, int(workers))
        self._uniform_dt = int(dt[0]) if np.all(dt == dt[0]) else 0
        self._dt_ns = dt

        q = q / qn[:, None]
        q0, q1 = q[:-1], q[1:]
        q1 = np.where(np.sum(q0 * q1, axis=1, keepdims=True) < 0.0, -q1, q1)
        phi = so3.quat_to_rotvec(so3.quat_multiply(so3.quat_conjugate(q0), q1))  # (N-1, 3) body frame
        theta2 = np.sum(phi * phi, axis=1)
        self._R = so3.quat_to_matrix(q)  # (N, 3, 3) imu -> map
        self._p = np.asarray(poses.p, dtype=float)
        self._phi = phi
        self.max_interval_angle = float(np.sqrt(theta2.max()))
        self._series = self.max_interval_angle <= _SERIES_MAX_ANGLE
        # one row per interval: R_k (9), phi_k (3), theta_k^2 (1), p_k (3), p_k+1 - p_k (3)
        table = np.empty((t.shape[0] - 1, 19))
        table[:, 0:9] = self._R[:-1].reshape(-1, 9)
        table[:, 9:12] = phi
        table[:, 12] = theta2
        table[:, 13:16] = self._p[:-1]
        table[:, 16:19] = self._p[1:] - self._p[:-1]
        self._table_T = np.ascontiguousarray(table.T)  # (19, N-1): gathers give contiguous rows

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    # ------------------------------------------------------------------ time lookup

    def locate(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interval index k (n,), fraction s in [0, 1] (n,) and a validity mask (n,) of query times.

        The fraction comes from int64 differences: exact far from the epoch.  Invalid
        (out-of-range, ``out_of_range="nan"``) rows get k = 0, s = 0 and valid = False.
        """
        t = np.asarray(t_ns)
        if t.dtype != np.int64:
            raise DataError(f"point times must be int64 nanoseconds, got dtype {t.dtype}")
        lo, hi = self.t0_ns, self.t_end_ns
        valid = np.ones(t.shape, dtype=bool)
        if t.size and (t.min() < lo or t.max() > hi):
            tol = self.tolerance_ns
            outside = (t < lo - tol) | (t > hi + tol)
            if outside.any():
                if self.out_of_range == "raise":
                    bad = int(t[outside][0])
                    raise DataError(
                        f"point time {bad} ns is outside the trajectory [{lo}, {hi}] ns "
                        f"({(bad - lo) * 1e-9:+.3f} s from its start); {int(outside.sum())} such points"
                    )
                if self.out_of_range == "nan":
                    valid = ~outside
            t = np.clip(t, lo, hi)
        n_int = self.t_ns.shape[0] - 1
        if self._uniform_dt:
            k = (t - lo) // self._uniform_dt
            np.minimum(k, n_int - 1, out=k)
            s = (t - lo - k * self._uniform_dt).astype(float) * (1.0 / self._uniform_dt)
        else:
            k = np.searchsorted(self.t_ns, t, side="right") - 1
            np.clip(k, 0, n_int - 1, out=k)
            s = (t - self.t_ns[k]).astype(float) / self._dt_ns[k].astype(float)
        if not valid.all():
            k = np.where(valid, k, 0)
            s = np.where(valid, s, 0.0)
        return k, s, valid

    # ------------------------------------------------------------------ poses

    def pose_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R_map_imu (n, 3, 3) and p_map_imu (n, 3) at int64 ns times (geodesic/linear interpolation).

        Rows outside the grid follow ``out_of_range`` (NaN rows for ``"nan"``).
        """
        t = np.atleast_1d(np.asarray(t_ns))
        k, s, valid = self.locate(t)
        R = self._R[k] @ so3.exp(self._phi[k] * s[:, None])
        p = self._p[k] + s[:, None] * (self._p[k + 1] - self._p[k])
        if not valid.all():
            R[~valid] = np.nan
            p[~valid] = np.nan
        return R, p

    def velocity_at(self, t_ns: np.ndarray, half_window_ns: int = 5_000_000) -> np.ndarray:
        """(n, 3) map-frame velocity, m/s, by the central difference of the interpolated positions over
        +-``half_window_ns`` (shortened to the grid at its ends); ``out_of_range`` as in :meth:`pose_at`."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        lo = np.maximum(t - half_window_ns, self.t_ns[0])
        hi = np.minimum(t + half_window_ns, self.t_ns[-1])
        hi = np.where(hi > lo, hi, lo + 1)
        _, p_lo = self.pose_at(lo)
        _, p_hi = self.pose_at(hi)
        v: np.ndarray = (p_hi - p_lo) / ((hi - lo) * 1e-9)[:, None]
        return v

    def sample(self, t_ns: np.ndarray) -> PoseSamples:
        """The interpolated trajectory at ``t_ns`` as PoseSamples (map <- imu)."""
        R, p = self.pose_at(t_ns)
        return PoseSamples(t_ns=np.atleast_1d(np.asarray(t_ns, dtype=np.int64)), p=p, q=so3.matrix_to_quat(R))

    # ------------------------------------------------------------------ points

    def _coeffs(self, s: np.ndarray, theta2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """a = sin(s th)/th, b = (1 - cos(s th))/th^2 (Taylor to (s th)^4 on fine grids)."""
        u = s * s * theta2
        if self._series:
            a = s * (1.0 - u * (1.0 / 6.0) * (1.0 - u * (1.0 / 20.0)))
            b = (s * s) * (0.5 - u * (1.0 / 24.0) * (1.0 - u * (1.0 / 30.0)))
            return a, b
        th = np.sqrt(theta2)
        small = th < 1e-4
        ths = np.where(small, 1.0, th)
        a = np.where(small, s * (1.0 - u / 6.0), np.sin(s * ths) / ths)
        b = np.where(small, s * s * (0.5 - u / 24.0), (1.0 - np.cos(s * ths)) / (ths * ths))
        return a, b

    def _forward_chunk(self, t: np.ndarray, x: np.ndarray, M: np.ndarray | None, lever: np.ndarray | None) -> np.ndarray:
        k, s, valid = self.locate(t)
        g = np.take(self._table_T, k, axis=1)  # (19, n): one gather, contiguous rows
        px, py, pz = g[9], g[10], g[11]
        a, b = self._coeffs(s, g[12])
        if M is None or lever is None:
            y = np.ascontiguousarray(x.T)
        else:
            y = M @ x.T
            y += lever[:, None]
        yx, yy, yz = y
        c1x, c1y, c1z = _cross(px, py, pz, yx, yy, yz)
        c2x, c2y, c2z = _cross(px, py, pz, c1x, c1y, c1z)
        zx = yx + a * c1x + b * c2x
        zy = yy + a * c1y + b * c2y
        zz = yz + a * c1z + b * c2z
        out = np.empty((3, t.shape[0]))
        for r in range(3):
            o = out[r]
            np.multiply(g[3 * r], zx, out=o)
            o += g[3 * r + 1] * zy
            o += g[3 * r + 2] * zz
            o += g[13 + r]
            o += s * g[16 + r]
        if not valid.all():
            out[:, ~valid] = np.nan
        return out

    def _inverse_chunk(self, t: np.ndarray, x: np.ndarray, M: np.ndarray | None, lever: np.ndarray | None) -> np.ndarray:
        k, s, valid = self.locate(t)
        g = np.take(self._table_T, k, axis=1)
        px, py, pz = g[9], g[10], g[11]
        a, b = self._coeffs(s, g[12])
        xT = x.T
        dx = xT[0] - g[13] - s * g[16]
        dy = xT[1] - g[14] - s * g[17]
        dz = xT[2] - g[15] - s * g[18]
        # z = R_k^T (x - p(t))
        zx = g[0] * dx + g[3] * dy + g[6] * dz
        zy = g[1] * dx + g[4] * dy + g[7] * dz
        zz = g[2] * dx + g[5] * dy + g[8] * dz
        # y = Exp(-s phi) z
        c1x, c1y, c1z = _cross(px, py, pz, zx, zy, zz)
        c2x, c2y, c2z = _cross(px, py, pz, c1x, c1y, c1z)
        y = np.empty((3, t.shape[0]))
        y[0] = zx - a * c1x + b * c2x
        y[1] = zy - a * c1y + b * c2y
        y[2] = zz - a * c1z + b * c2z
        if M is not None and lever is not None:
            y -= lever[:, None]
            y = M.T @ y
        if not valid.all():
            y[:, ~valid] = np.nan
        return y

    def _run(self, fn: Callable[[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray],
             t_ns: np.ndarray, xyz: np.ndarray, mount: Mount | None) -> np.ndarray:
        t = np.asarray(t_ns)
        x = np.ascontiguousarray(xyz, dtype=float)
        if x.ndim != 2 or x.shape[1] != 3 or t.shape != (x.shape[0],):
            raise DataError(f"expected (n,) times and (n, 3) points, got {t.shape} and {x.shape}")
        M = lever = None
        if mount is not None and not mount.is_identity:
            M, lever = mount.M_imu_scanner, mount.l_imu_scanner
        n = x.shape[0]
        if n <= CHUNK:
            return fn(t, x, M, lever).T
        out = np.empty((3, n))  # coordinate-major: chunks write contiguous rows

        def work(i0: int) -> None:
            i1 = min(i0 + CHUNK, n)
            out[:, i0:i1] = fn(t[i0:i1], x[i0:i1], M, lever)

        bounds = list(range(0, n, CHUNK))
        if self.workers == 1:
            for i0 in bounds:
                work(i0)
        else:
            if self.out_of_range == "raise":
                self.locate(np.array([t.min(), t.max()], dtype=np.int64))  # raise before threading
            with ThreadPoolExecutor(max_workers=self.workers) as pool:
                list(pool.map(work, bounds))
        return out.T

    def imu_to_map(self, t_ns: np.ndarray, x_imu: np.ndarray, mount: Mount | None = None) -> np.ndarray:
        """x_map = R(t) x_imu + p(t) per point; (n,) int64 ns, (n, 3) m -> (n, 3) m.

        The result is a transposed view of a (3, n) array (column-major (n, 3)): each
        coordinate column is contiguous; use ``np.ascontiguousarray`` where rows are needed.

        With ``mount`` the input is in the scanner frame: x_imu = M x + l is applied first.
        """
        return self._run(self._forward_chunk, t_ns, x_imu, mount)

    def map_to_imu(self, t_ns: np.ndarray, x_map: np.ndarray, mount: Mount | None = None) -> np.ndarray:
        """x_imu = R(t)^T (x_map - p(t)) per point (the inverse of :meth:`imu_to_map`).

        With ``mount`` the output is in the scanner frame: M^T (x_imu - l).
        """
        return self._run(self._inverse_chunk, t_ns, x_map, mount)
