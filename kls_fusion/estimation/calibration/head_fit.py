"""The imu's tilt against the rotation axis from an adjusted trajectory and the encoder.

The base's angular rate through the head model (:meth:`kls_fusion.geometry.head.HeadModel.base_rate`)
is the platform's, smooth against the head's rotation; a tilt error ``d`` adds ``J d``
(:meth:`~kls_fusion.geometry.head.HeadModel.base_rate_jacobian`), which turns with the head angle.  Both
sides are high-passed by the same filter (minus a centred moving average over one turn of the head,
which removes the platform's slower rates) and ``d`` is their least-squares fit over the samples where the
head turns.  The 1-sigma is the spread of the fits of ``BLOCKS`` consecutive parts of the run (the
residuals are correlated in time, so the formal least-squares sigma would be too small).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.geometry.head import HeadModel

BLOCKS = 8
MIN_ROWS_PER_BLOCK = 50


@dataclass(frozen=True)
class TiltFit:
    """correction (2,) rad to the model's tilt (x, y), its 1-sigma (2,) rad (inf when not fitted),
    samples used and, when not fitted, the reason."""

    correction: np.ndarray
    sigma: np.ndarray
    n: int
    reason: str = ""

    @property
    def fitted(self) -> bool:
        return not self.reason


def _high_pass(x: np.ndarray, w: int) -> np.ndarray:
    """x (n, ...) minus its centred moving average over w samples (odd); the first and last w // 2
    samples are NaN."""
    n = x.shape[0]
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x], axis=0), axis=0)
    h = w // 2
    out = np.full_like(x, np.nan)
    if n > w:
        out[h:n - h] = x[h:n - h] - (c[w:] - c[:-w]) / w
    return out


def fit_axis_tilt(head: HeadModel, t_s: np.ndarray, omega_imu: np.ndarray, encoder: np.ndarray,
                  encoder_rate: np.ndarray, *, window_s: float | None = None, min_rate: float = 0.5) -> TiltFit:
    """The tilt correction from samples at uniform times t_s (n,) s: the trajectory's angular rate
    (n, 3) rad/s in imu axes, the encoder reading (n,) rad and rate (n,) rad/s (module docstring);
    rows where the head turns slower than ``min_rate`` rad/s are left out.  ``window_s`` None: one turn
    of the head at its median rate (the moving average of the tilt's signal over a turn is zero)."""
    t = np.asarray(t_s, dtype=float)
    nothing = TiltFit(np.zeros(2), np.full(2, np.inf), 0, "")
    if t.shape[0] < 3:
        return TiltFit(nothing.correction, nothing.sigma, 0, "too few samples")
    dt = float(np.median(np.diff(t)))
    if window_s is None:
        window_s = 2.0 * np.pi / max(float(np.median(np.abs(encoder_rate))), min_rate)
    w = max(3, int(round(window_s / dt)) | 1)
    y = _high_pass(head.base_rate(omega_imu, encoder_rate, encoder), w)  # (n, 3)
    J = _high_pass(head.base_rate_jacobian(omega_imu, encoder)[:, :, :2], w)  # (n, 3, 2)
    use = np.isfinite(y).all(axis=1) & (np.abs(np.asarray(encoder_rate, dtype=float)) >= min_rate)
    idx = np.flatnonzero(use)
    if idx.shape[0] < BLOCKS * MIN_ROWS_PER_BLOCK:
        return TiltFit(nothing.correction, nothing.sigma, int(idx.shape[0]),
                       f"the head turns faster than {min_rate:.2f} rad/s in only {idx.shape[0]} samples")

    def solve(rows: np.ndarray) -> np.ndarray:
        A = J[rows].reshape(-1, 2)
        b = -y[rows].reshape(-1)
        out: np.ndarray = np.linalg.lstsq(A, b, rcond=None)[0]
        return out

    d = solve(idx)
    parts = np.stack([solve(part) for part in np.array_split(idx, BLOCKS)])
    sigma = np.std(parts, axis=0, ddof=1) / np.sqrt(BLOCKS)
    return TiltFit(d, sigma, int(idx.shape[0]))
