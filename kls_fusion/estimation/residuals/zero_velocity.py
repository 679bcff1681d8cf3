"""Zero-velocity residuals at standstill (steps 3 and 6): the base does not move.

The base origin sits on the rotation axis at ``-l`` from the imu origin (``l = extrinsics.l_base_imu``,
imu axes), so while the head turns the imu circles the axis and its own velocity is not zero; the
base's is (MATH.md symbols, omega the spline's body rate):

    v_base(t) = v(t) - R(t) (omega(t) x l),   r = v_base / sigma   (3 rows, map axes, m/s)

at times t on the IMU clock (the splines' time base) inside each standstill interval.

Jacobians (right perturbations of the control rotations, ``y = omega x l``):
``dr/dc_j = w'_j I / sigma`` (the velocity basis), ``dr/deps_j = (R [y]x J_R,j + R [l]x J_omega,j) / sigma``.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.estimation.inertial.standstill import Standstill
from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss
from kls_fusion.estimation.spline import trajectory as tm
from kls_fusion.geometry import so3

NS = 1_000_000_000


class ZeroVelocityResidual:
    """The base's velocity at times t_s (n,) s on the spline clock, 1-sigma ``sigma`` m/s per axis;
    l_base_imu (3,) m the imu origin from the base origin on the axis (imu axes)."""

    dim = 3

    def __init__(self, model: tm.TrajectoryModel, t_s: np.ndarray, l_base_imu: np.ndarray, sigma: float,
                 name: str = "zero_velocity") -> None:
        if not sigma > 0:
            raise ConfigError(f"config key 'standstill.zupt_sigma' must be positive, got {sigma!r}")
        self.model = model
        self.t_s = np.asarray(t_s, dtype=float)
        self.l = np.asarray(l_base_imu, dtype=float).reshape(3)
        self.sigma = float(sigma)
        self.name = name
        self.loss: RobustLoss | None = None

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        t = self.t_s
        rot = self.model.rotation(params).evaluate(t, derivatives=1, jacobians=jacobians)
        start_p, ws, (_, v) = self.model.position(params).evaluate_all(t, 1)
        assert rot.omega is not None
        y = np.cross(rot.omega, self.l)
        v_base = v - np.einsum("nij,nj->ni", rot.R, y)
        r = v_base / self.sigma
        if not jacobians:
            return Linearization(r, [], v_base)
        n = len(t)
        w1 = ws[1] / self.sigma  # (n, order): velocity basis
        eye = np.eye(3)
        vp = np.concatenate([w1[:, j, None, None] * eye for j in range(tm.POSITION_ORDER)], axis=2)
        assert rot.J_R is not None and rot.J_omega is not None
        A = rot.R @ so3.hat(y) / self.sigma
        B = rot.R @ so3.hat(np.broadcast_to(self.l, (n, 3))) / self.sigma
        vr = np.concatenate([A @ rot.J_R[:, j] + B @ rot.J_omega[:, j] for j in range(tm.ROTATION_ORDER)], axis=2)
        blocks = [JacobianBlock(tm.POSITION, tm.spline_columns(start_p, tm.POSITION_ORDER), vp),
                  JacobianBlock(tm.ROTATION, tm.spline_columns(rot.start, tm.ROTATION_ORDER), vr)]
        return Linearization(r, blocks, v_base)


def standstill_times(model: tm.TrajectoryModel, intervals: tuple[tuple[int, int], ...], rate_hz: float) -> np.ndarray:
    """(m,) s on the spline clock: every 1/rate_hz inside each interval [(start_ns, end_ns)] (IMU
    stamps) that lies within the knot grid."""
    if not rate_hz > 0:
        raise ConfigError(f"config key 'standstill.sample_hz' must be positive, got {rate_hz!r}")
    step = int(round(NS / rate_hz))
    parts = [np.arange(a, b + 1, step, dtype=np.int64) for a, b in intervals]
    if not parts:
        return np.zeros(0)
    t = model.seconds(np.concatenate(parts))
    g = model.grid
    out: np.ndarray = t[(t >= g.t0_s) & (t < g.t_end_s)]
    return out


def standstill_residual(model: tm.TrajectoryModel, standstill: Standstill | None, cfg: Config) -> ZeroVelocityResidual | None:
    """The zero-velocity block of the run's standstill intervals under ``standstill.*`` (None when
    ``standstill.enabled`` is off or no interval lies in the knot grid)."""
    sc = cfg.standstill
    if standstill is None or not sc.enabled:
        return None
    t = standstill_times(model, standstill.intervals, sc.sample_hz)
    if not len(t):
        return None
    return ZeroVelocityResidual(model, t, np.asarray(cfg.extrinsics.l_base_imu, dtype=float), sc.zupt_sigma)
