"""The IMU calibration priors of the config, resolved per axis: what steps 2, 3 and 6 and the live
engine start from.

``imu.gyro.scale_prior_ppm`` / ``scale_prior_sigma_ppm`` and ``imu.gyro.bias_prior`` /
``bias_prior_sigma`` are the per-axis priors ``kls-fusion calibrate`` writes (the rotating head as a
rotary table); an empty sigma list means ``scale_sigma_ppm`` / ``turn_on_bias_sigma`` on every axis.
The IMU model is ``m = (I + S) x + b`` (MATH.md "IMU measurement model").
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np


class GyroPriorKeys(Protocol):
    """The prior keys of ``imu.gyro`` (:class:`kls_fusion.config.GyroConfig`)."""

    @property
    def turn_on_bias_sigma(self) -> float: ...
    @property
    def scale_sigma_ppm(self) -> float: ...
    @property
    def scale_prior_ppm(self) -> Sequence[float]: ...
    @property
    def scale_prior_sigma_ppm(self) -> Sequence[float]: ...
    @property
    def bias_prior(self) -> Sequence[float]: ...
    @property
    def bias_prior_sigma(self) -> Sequence[float]: ...


def _per_axis(values: list[float], default: float) -> np.ndarray:
    """(3,) the three configured values, else ``default`` on every axis (an empty list)."""
    return np.asarray(values if len(values) == 3 else [default] * 3, dtype=float)


def gyro_scale_prior(gyro: GyroPriorKeys) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), 1-sigma (3,)) of the gyro scale factors S (dimensionless, not ppm)."""
    mean = 1e-6 * _per_axis(list(gyro.scale_prior_ppm), 0.0)
    sigma = 1e-6 * _per_axis(list(gyro.scale_prior_sigma_ppm), float(gyro.scale_sigma_ppm))
    return mean, sigma


def gyro_bias_prior(gyro: GyroPriorKeys) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), 1-sigma (3,)) of the gyro turn-on bias b, rad/s."""
    mean = _per_axis(list(gyro.bias_prior), 0.0)
    sigma = _per_axis(list(gyro.bias_prior_sigma), float(gyro.turn_on_bias_sigma))
    return mean, sigma
