"""Time-correlated GNSS errors: a first-order Gauss-Markov bias of the antenna position.

RTK positions are not white: multipath and residual atmospheric errors hold for minutes.  With
``gnss.correlated.fraction = f > 0`` (a fraction of the variance) the receiver's covariance Sigma of
each RTK-fixed epoch is split into a white part ``(1 - f) Sigma`` and a bias ``b(t)`` (per map axis,
standard deviation ``sqrt(f) sigma_axis`` with sigma_axis the median 1-sigma of the fixed epochs; float
epochs keep their whole covariance as white noise) that follows

    b_k = phi b_{k-1} + w_k,  phi = exp(-dt / tau),  w_k ~ N(0, sigma_b^2 (1 - phi^2)),

with knots every ``gnss.correlated.knot_spacing_s`` (dt) and ``tau = gnss.correlated.time_s``, linear
between knots; the GNSS residual becomes ``p(t) + R(t) l_g + b(t) - p~`` (the GNSS model of
MATH.md with a bias term).  In
the GNSS/IMU adjustment nothing separates b from the trajectory, so b stays at zero there and
only the reported sigmas grow.  In the joint adjustment the planes tie together the passes of
a place minutes apart, which a white error model cannot use: it treats each pass's position as
known to sigma / sqrt(epochs), while the passes' biases differ by centimetres.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.estimation.solver.problem import JacobianBlock, Linearization, ParameterBlock, RobustLoss

GNSS_BIAS = "gnss_bias"


@dataclass(frozen=True)
class GnssBiasModel:
    """Knots t0_s + k dt_s (k = 0..m-1, seconds of the trajectory's time base), the bias's
    stationary 1-sigma per map axis (3,) m, and the correlation time tau_s."""

    t0_s: float
    dt_s: float
    m: int
    sigma: np.ndarray
    tau_s: float

    @classmethod
    def covering(cls, t_start_s: float, t_end_s: float, dt_s: float, sigma: np.ndarray, tau_s: float) -> GnssBiasModel:
        """Knots every dt_s > 0 over [t_start_s, t_end_s] (the config's positivity rules hold dt_s, tau_s)."""
        m = int(np.floor((t_end_s - t_start_s) / dt_s)) + 2
        return cls(float(t_start_s), float(dt_s), m, np.asarray(sigma, float).reshape(3), float(tau_s))

    @property
    def phi(self) -> float:
        return float(np.exp(-self.dt_s / self.tau_s))

    def knot_times(self) -> np.ndarray:
        return self.t0_s + self.dt_s * np.arange(self.m)

    def interpolation(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(first knot (n,), weight of the second knot (n,)) of times t_s (clamped to the range)."""
        x = np.clip((np.asarray(t_s, float) - self.t0_s) / self.dt_s, 0.0, self.m - 1 - 1e-9)
        k = np.floor(x).astype(np.int64)
        return k, x - k

    def evaluate(self, b: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        k, u = self.interpolation(t_s)
        out: np.ndarray = (1.0 - u)[:, None] * b[k] + u[:, None] * b[k + 1]
        return out

    def jacobian(self, sqrt_info: np.ndarray, t_s: np.ndarray) -> JacobianBlock:
        """d r / d b for residuals ``sqrt_info (b(t) + ...)``: 6 columns per epoch."""
        k, u = self.interpolation(t_s)
        cols = np.concatenate([k[:, None] * 3 + np.arange(3), (k + 1)[:, None] * 3 + np.arange(3)], axis=1)
        vals = np.concatenate([(1.0 - u)[:, None, None] * sqrt_info, u[:, None, None] * sqrt_info], axis=2)
        return JacobianBlock(GNSS_BIAS, cols, vals)

    def parameter(self) -> ParameterBlock:
        keys = np.repeat(self.knot_times(), 3)
        return ParameterBlock(GNSS_BIAS, np.zeros((self.m, 3)), time_key=keys)


def gnss_bias_model(gcfg: Any, t_s: np.ndarray, cov: np.ndarray, fixed: np.ndarray) -> GnssBiasModel:
    """The bias process of the epochs at t_s (n,) with covariances (n, 3, 3) from the ``gnss``
    config section: sigma per axis = sqrt(correlated.fraction) x the median 1-sigma of the fixed
    epochs (of all epochs when none is fixed)."""
    sel = fixed if np.any(fixed) else np.ones(len(t_s), bool)
    sigma = np.sqrt(gcfg.correlated.fraction) * np.median(np.sqrt(np.diagonal(cov[sel], axis1=1, axis2=2)), axis=0)
    return GnssBiasModel.covering(float(np.min(t_s)), float(np.max(t_s)), gcfg.correlated.knot_spacing_s, sigma,
                                  gcfg.correlated.time_s)


@dataclass
class GaussMarkovPrior:
    """The bias process as residuals: ``b_0 / sigma`` and ``(b_k - phi b_{k-1}) / (sigma sqrt(1 - phi^2))``."""

    model: GnssBiasModel
    name: str = "gnss_bias_process"
    dim: int = 3
    loss: RobustLoss | None = None

    def linearize(self, params: Mapping[str, ParameterBlock], jacobians: bool) -> Linearization:
        b = params[GNSS_BIAS].value
        phi = self.model.phi
        s0 = self.model.sigma
        sd = s0 * np.sqrt(1.0 - phi * phi)
        raw = np.vstack([b[:1], b[1:] - phi * b[:-1]])
        scale = np.vstack([s0[None, :], np.broadcast_to(sd, (b.shape[0] - 1, 3))])
        r = raw / scale
        blocks = []
        if jacobians:
            m = b.shape[0]
            k = np.arange(m)
            prev = np.maximum(k - 1, 0)
            cols = np.concatenate([prev[:, None] * 3 + np.arange(3), k[:, None] * 3 + np.arange(3)], axis=1)
            vals = np.zeros((m, 3, 6))
            inv = 1.0 / scale
            vals[:, :, 3:] = inv[:, :, None] * np.eye(3)
            vals[1:, :, :3] = -phi * inv[1:, :, None] * np.eye(3)
            blocks.append(JacobianBlock(GNSS_BIAS, cols, vals))
        return Linearization(r, blocks, raw)
