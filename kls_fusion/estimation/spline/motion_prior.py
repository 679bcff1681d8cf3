"""Weak smoothness priors on the trajectory splines (white-noise jerk / angular acceleration).

With knots at the IMU rate, one sample per segment leaves near-null spline modes (a
Nyquist-rate zig-zag of the control points when samples sit mid-segment, and the last
control points when they sit on knots).  A continuous-time prior ``int |jerk|^2 / q_j dt``
and ``int |alpha|^2 / q_a dt`` with large densities (defaults 100 m/s^3/sqrt(Hz) and
10 rad/s^2/sqrt(Hz), crossing the IMU's own white noise far above the Nyquist frequency)
makes the normal matrix regular without measurably biasing the motion.

* jerk prior: per segment i, ``r_i = jerk_i sqrt(dt) / q_j`` (the cubic spline's jerk is
  constant per segment);
* angular-acceleration prior: per consecutive control pair,
  ``r_k = (d_{k+1} - d_k) / dt^2 * sqrt(dt) / q_a`` with ``d_k = Log(R_k^T R_{k+1})``
  (both vectors in the frame of R_{k+1}, since ``Exp(d) d = d``).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss
from kls_fusion.estimation.spline.bspline import KnotGrid, basis_weights
from kls_fusion.estimation.spline.trajectory import POSITION, POSITION_ORDER, ROTATION, spline_columns
from kls_fusion.geometry import so3


class JerkPrior:
    """White-noise jerk prior on the position spline (3 rows per segment)."""

    dim = 3
    loss: RobustLoss | None = None

    def __init__(self, grid: KnotGrid, density: float, name: str = "jerk_prior") -> None:
        self.grid = grid
        self.name = name
        self.scale = np.sqrt(grid.dt_s) / density
        self.w3 = basis_weights(np.array([0.5]), POSITION_ORDER, 3, grid.dt_s)[0]  # (4,)

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        c = params[POSITION].value
        ns = self.grid.n_segments
        idx = np.arange(ns)[:, None] + np.arange(POSITION_ORDER)
        jerk = np.einsum("k,nkd->nd", self.w3, c[idx])
        r = jerk * self.scale
        blocks = []
        if jacobians:
            vals = np.concatenate([self.w3[l] * self.scale * np.broadcast_to(np.eye(3), (ns, 3, 3)) for l in range(POSITION_ORDER)], axis=2)
            blocks.append(JacobianBlock(POSITION, spline_columns(np.arange(ns), POSITION_ORDER), vals))
        return Linearization(r, blocks, jerk)


class AngularAccelerationPrior:
    """White-noise angular-acceleration prior on the rotation spline (3 rows per control triple)."""

    dim = 3
    loss: RobustLoss | None = None

    def __init__(self, grid: KnotGrid, density: float, name: str = "angular_acceleration_prior") -> None:
        self.grid = grid
        self.name = name
        self.scale = np.sqrt(grid.dt_s) / (density * grid.dt_s**2)

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        R = params[ROTATION].value
        D = so3.log(np.swapaxes(R[:-1], 1, 2) @ R[1:])  # (m-1, 3)
        diff = D[1:] - D[:-1]
        r = diff * self.scale
        blocks = []
        if jacobians:
            k = diff.shape[0]
            Jl0 = so3.right_jacobian_inv(-D[:-1])
            Jr0 = so3.right_jacobian_inv(D[:-1])
            Jl1 = so3.right_jacobian_inv(-D[1:])
            Jr1 = so3.right_jacobian_inv(D[1:])
            vals = np.concatenate([Jl0, -Jl1 - Jr0, Jr1], axis=2) * self.scale
            blocks.append(JacobianBlock(ROTATION, spline_columns(np.arange(k), 3), vals))
        return Linearization(r, blocks, diff / self.grid.dt_s**2)
