"""The continuous-time trajectory as parameter blocks of a Problem.

Position ``p(t)`` (imu origin in map ENU, m): uniform cubic B-spline, block ``position``
(m_p, 3); orientation ``R(t)`` (imu -> map): quadratic cumulative rotation B-spline, block
``rotation`` (m_r, 3, 3); both on one knot grid (spacing = IMU period by default).  IMU
biases: piecewise-linear (order-2) splines ``gyro_bias``/``accel_bias`` (m_b, 3) on a
coarser grid.  Globals: ``gyro_scale``/``accel_scale`` (3,) diagonal of S, ``imu_delay``
(1,) s, ``l_gnss`` (3,) m in imu axes.

:class:`TrajectoryModel` knows the grids and the reference epoch and turns the parameter
values into spline objects; residual blocks (IMU, GNSS, and later planes) use it to
evaluate poses with Jacobian blocks at their measurement times.

Time base.  ``time_base='imu'`` (default): the splines run on the IMU clock, i.e. spline
time = physical time + delay.  IMU residuals are then evaluated at their stamps and do not
depend on the delay at all, while every other sensor stamped in physical time (GNSS, and
the scanner in step 6) is evaluated at ``t + delta`` (:meth:`TrajectoryModel.spline_time`).
This is the same model as eq. 2.4, but the delay enters through smooth quantities (v, R
omega l_g at the GNSS epochs): with knots at the IMU rate the splines reproduce every IMU
sample, so in the other parameterization (``time_base='physical'``, IMU evaluated at
``s - delta``) the IMU cost as a function of delta has the sample-noise autocorrelation's
width (one IMU period) and LM steps in delta larger than ~dt/4 fail.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.solver.problem import ParameterBlock
from kls_fusion.estimation.spline.bspline import KnotGrid, RdSpline
from kls_fusion.estimation.spline.so3_spline import So3Spline

POSITION = "position"
ROTATION = "rotation"
GYRO_BIAS = "gyro_bias"
ACCEL_BIAS = "accel_bias"
GYRO_SCALE = "gyro_scale"
ACCEL_SCALE = "accel_scale"
IMU_DELAY = "imu_delay"
L_GNSS = "l_gnss"

POSITION_ORDER = 4
ROTATION_ORDER = 3
BIAS_ORDER = 2


@dataclass(frozen=True)
class TrajectoryModel:
    """Reference epoch ``t_ref_ns`` (int64 ns; maths time = seconds after it), the
    trajectory knot grid and the bias knot grid (seconds after t_ref_ns)."""

    t_ref_ns: int
    grid: KnotGrid
    bias_grid: KnotGrid
    time_base: str = "imu"  # 'imu': spline time = physical time + delay; 'physical'

    def delay(self, params: Mapping[str, ParameterBlock]) -> float:
        """Current IMU delay (s); 0 when there is no delay block."""
        blk = params.get(IMU_DELAY)
        return 0.0 if blk is None else float(blk.value.reshape(-1)[0])

    def spline_time(self, t_phys_s: np.ndarray, params: Mapping[str, ParameterBlock]) -> np.ndarray:
        """Spline time (s) of physical times t_phys_s (s after the reference epoch)."""
        t = np.asarray(t_phys_s, dtype=float)
        return t + self.delay(params) if self.time_base == "imu" else t

    def imu_time(self, t_stamp_s: np.ndarray, params: Mapping[str, ParameterBlock]) -> np.ndarray:
        """Spline time (s) of IMU stamps t_stamp_s."""
        t = np.asarray(t_stamp_s, dtype=float)
        return t if self.time_base == "imu" else t - self.delay(params)

    def seconds(self, t_ns: np.ndarray) -> np.ndarray:
        """float64 seconds after the reference epoch of int64 ns stamps."""
        return (np.asarray(t_ns, dtype=np.int64) - np.int64(self.t_ref_ns)).astype(np.float64) * 1e-9

    def position(self, params: Mapping[str, ParameterBlock]) -> RdSpline:
        return RdSpline(self.grid, params[POSITION].value, POSITION_ORDER)

    def rotation(self, params: Mapping[str, ParameterBlock]) -> So3Spline:
        return So3Spline(self.grid, params[ROTATION].value, ROTATION_ORDER)

    def bias(self, params: Mapping[str, ParameterBlock], name: str) -> RdSpline:
        return RdSpline(self.bias_grid, params[name].value, BIAS_ORDER)

    def time_keys(self) -> dict[str, np.ndarray]:
        """Per tangent coordinate ordering keys (s) of the time-dependent blocks."""
        tp = np.repeat(self.grid.control_times(POSITION_ORDER), 3)
        tr = np.repeat(self.grid.control_times(ROTATION_ORDER), 3)
        tb = np.repeat(self.bias_grid.control_times(BIAS_ORDER), 3)
        return {POSITION: tp, ROTATION: tr, GYRO_BIAS: tb, ACCEL_BIAS: tb + 1e-9}


def spline_columns(start: np.ndarray, order: int, dim: int = 3) -> np.ndarray:
    """(n, order*dim) local tangent columns of control points start..start+order-1."""
    cols = (start[:, None, None] + np.arange(order)[None, :, None]) * dim + np.arange(dim)[None, None, :]
    out: np.ndarray = cols.reshape(start.shape[0], order * dim)
    return out


class StickyWindows:
    """Spline Jacobian columns whose sparsity pattern survives small shifts of the times.

    A measurement at spline time t touches the ``order`` control points from its segment's
    start; when t moves across a knot (the IMU delay changes, moving every scanner feature
    along the splines) it touches a new one, the normal matrix gets a new entry, and the
    sparse Cholesky's symbolic analysis is redone (on the full car run ~15 s per LM iteration).
    Here every row gets a window of ``order + 1`` control points, fixed at its first
    linearization: rows within ``margin`` (fraction of a knot spacing) of a knot hold the
    neighbour across it as a structural entry (value 1e-100, whose square stays above
    underflow); the others hold an exact zero there, which the problem drops -- so only the
    rows that may cross a knot widen the pattern.  A row that moves out of its window is
    re-based (its pattern changes once), and with it every row that has come near a knot
    since its reference.
    """

    def __init__(self, order: int, margin: float = 0.05) -> None:
        self.order = order
        self.margin = margin
        self.base: np.ndarray | None = None  # (n,) first control point of each row's window
        self.padded: np.ndarray | None = None  # (n,) rows holding the structural neighbour

    def select(self, keep: np.ndarray) -> StickyWindows:
        """The windows of the rows ``keep`` (boolean mask or indices), for a block with only those rows."""
        out = StickyWindows(self.order, self.margin)
        if self.base is not None and self.padded is not None:
            out.base, out.padded = self.base[keep], self.padded[keep]
        return out

    def _reference(self, start: np.ndarray, frac: np.ndarray, m_ctrl: int) -> tuple[np.ndarray, np.ndarray]:
        left = frac < self.margin
        padded = left | (frac > 1.0 - self.margin)
        base = np.clip(start - left.astype(np.int64), 0, max(m_ctrl - self.order - 1, 0))
        return base, padded

    def place(self, start: np.ndarray, frac: np.ndarray, vals: np.ndarray, m_ctrl: int,
              dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """(cols (n, (order+1) dim), vals (n, rows, (order+1) dim)) for the current segment starts
        ``start`` (n,), the times' fractions of a knot spacing ``frac`` (n,) and the Jacobian
        values ``vals`` (n, rows, order dim) of control points start..start+order-1."""
        n = start.shape[0]
        if self.base is None or self.padded is None or self.base.shape[0] != n:
            self.base, self.padded = self._reference(start, frac, m_ctrl)
        off = start - self.base
        out_of_window = (off < 0) | (off > 1)
        if np.any(out_of_window):
            # the pattern changes anyway: take along the rows that have come near a knot since
            # their reference (a large first step in the delay), so that they do not cross later
            near_left, near_right = frac < self.margin, frac > 1.0 - self.margin
            redo = out_of_window | (near_left & (off == 0)) | (near_right & (off == 1))
            b, p = self._reference(start[redo], frac[redo], m_ctrl)
            self.base = self.base.copy()
            self.padded = self.padded | (near_left & (off == 1)) | (near_right & (off == 0))
            self.base[redo], self.padded[redo] = b, p
            off = start - self.base
        width = (self.order + 1) * dim
        out = np.zeros((n, vals.shape[1], width))
        used = vals.copy()
        used[used == 0.0] = 1e-100  # an exact zero (a time on a knot) would leave the pattern too
        slots = (off[:, None] * dim + np.arange(self.order * dim)[None, :])  # (n, order dim)
        np.put_along_axis(out, np.broadcast_to(slots[:, None, :], used.shape), used, axis=2)
        spare = np.where(off == 0, self.order, 0)  # the slot not used by this row
        spare_cols = spare[:, None] * dim + np.arange(dim)[None, :]
        fill = np.where(self.padded, 1e-100, 0.0)[:, None, None]
        np.put_along_axis(out, np.broadcast_to(spare_cols[:, None, :], (n, vals.shape[1], dim)),
                          np.broadcast_to(fill, (n, vals.shape[1], dim)), axis=2)
        return spline_columns(self.base, self.order + 1, dim), out
