"""IMU biases as random walks: piecewise-linear bias splines with random-walk priors.

A bias ``b(t)`` (3 axes) is linear between knots every ``spacing`` seconds (order-2 B-spline,
block (m_b, 3)).  Sampled at its knots a random walk with rate-random-walk density K
(rad/s^2/sqrt(Hz) or m/s^3/sqrt(Hz)) gives exactly ``b_{j+1} - b_j ~ N(0, K^2 spacing)``,
and linear interpolation is its conditional mean in between (a Brownian bridge).  The
first knot carries the turn-on prior ``b_0 ~ N(0, sigma_turn_on^2)``.

The bias instability B of the Allan-variance model (imu.*_bias_instability; a slowly varying,
correlated bias, not a random walk) is admitted as the random walk that reaches B in
``BIAS_INSTABILITY_TIME_S``: the process density is sqrt(K^2 + B^2 / 100 s)
(:func:`bias_process_density`), in the Kalman filter and in the batch alike.
"""
from __future__ import annotations

import numpy as np

from kls_fusion.estimation.solver.problem import DifferencePrior, PriorResidual
from kls_fusion.estimation.spline.bspline import KnotGrid

BIAS_INSTABILITY_TIME_S = 100.0


def bias_process_density(random_walk: float, instability: float) -> float:
    """Random-walk density of the bias process: sqrt(K^2 + B^2 / BIAS_INSTABILITY_TIME_S)."""
    return float(np.sqrt(random_walk**2 + instability**2 / BIAS_INSTABILITY_TIME_S))


def bias_grid(t_start_s: float, t_end_s: float, spacing_s: float) -> KnotGrid:
    """Knots every ``spacing_s`` from t_start_s covering t_end_s (at least one segment).

    The spacing is shrunk so that the knots end exactly at t_end_s (no extrapolated end).
    """
    span = max(t_end_s - t_start_s, 1e-9)
    n = max(1, int(np.ceil(span / spacing_s - 1e-9)))
    return KnotGrid(t_start_s, span / n, n)


def random_walk_prior(name: str, param: str, grid: KnotGrid, density: float) -> DifferencePrior:
    """b_{j+1} - b_j ~ N(0, density^2 dt) between consecutive knots of ``grid``."""
    sigma = max(density, 1e-30) * np.sqrt(grid.dt_s)
    return DifferencePrior(name, param, np.full(grid.n_segments, sigma))


def turn_on_prior(name: str, param: str, sigma: float) -> PriorResidual:
    """b_0 ~ N(0, sigma^2) per axis on the first knot (flat indices 0, 1, 2)."""
    return PriorResidual(name, param, np.arange(3), np.zeros(3), np.full(3, max(sigma, 1e-30)))
