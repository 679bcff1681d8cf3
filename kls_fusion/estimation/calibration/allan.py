"""Allan variance of a static IMU recording and the IEEE-952 noise parameters.

Overlapping Allan variance of a rate signal x (rad/s or m/s^2) sampled at ``rate_hz``
(IEEE Std 952 / 1554; NIST SP 1065 eq. 14), computed from the cumulative sum
``theta_j = tau0 sum_{i<j} x_i`` for each cluster size m (tau = m tau0)::

    avar(tau) = sum_j (theta_{j+2m} - 2 theta_{j+m} + theta_j)^2 / (2 tau^2 (n + 1 - 2m))

Stamps with gaps (an interval above 1.5 median periods) split the data into segments whose
sums and counts are pooled, so a dropped message does not bias the curve.

Noise model (MATH.md, "Noise"), fitted to the whole curve::

    avar(tau) = N^2 / tau + (2 ln 2 / pi) B^2 + K^2 tau / 3

N: white noise density (angle/velocity random walk; N = adev at tau = 1 s on the slope -1/2
line); B: bias instability (flicker floor, adev = 0.664 B); K: rate random walk (K =
adev at tau = 3 s on the slope +1/2 line).  The fit is a non-negative weighted least
squares in variance space, re-weighted with the model (var(avar_hat) = 2 avar^2 / edf,
edf from Howe, Allan & Barnes 1981 for the dominant noise type at each tau).  The graphical
readings (slope lines, B = min / 0.664) are returned alongside.  Neighbouring taus of an
overlapping estimate are strongly correlated, so no formal sigma is given for N, B, K;
``edf`` gives the per-tau reliability.  Units: gyro N rad/s/sqrt(Hz) = rad/sqrt(s),
K rad/s^2/sqrt(Hz), B rad/s; accelerometer m/s^2/sqrt(Hz), m/s^3/sqrt(Hz), m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import nnls

from kls_fusion.errors import DataError
from kls_fusion.types import ImuSamples

FLICKER = 2.0 * math.log(2.0) / math.pi  # avar of bias instability B: FLICKER * B^2
B_FACTOR = math.sqrt(FLICKER)  # 0.664


@dataclass(frozen=True, eq=False)
class AllanCurve:
    """Overlapping Allan deviation: tau_s (m,), adev (m, d), edf (m,) effective degrees of
    freedom for white noise (a reliability indicator), n_terms (m,) pooled number of
    second differences; rate_hz, n_samples, duration_s of the data."""

    tau_s: np.ndarray
    adev: np.ndarray
    n_terms: np.ndarray
    edf: np.ndarray
    rate_hz: float
    n_samples: int
    duration_s: float


@dataclass(frozen=True, eq=False)
class NoiseParameters:
    """Fitted noise parameters per axis (d,): white (N), bias_instability (B), random_walk (K).

    ``*_slope`` are the IEEE-952 graphical readings: N from the -1/2 line at tau = 1 s and K
    from the +1/2 line at tau = 3 s (NaN where the curve has no such region), B = min adev /
    0.664 at tau_min_s (over taus with edf >= 30; it overestimates B where white noise or
    rate random walk still contribute at the minimum -- the fit does not).  ``fit_rms`` is the
    RMS log10 misfit of the fitted adev curve.
    """

    white: np.ndarray
    bias_instability: np.ndarray
    random_walk: np.ndarray
    white_slope: np.ndarray
    random_walk_slope: np.ndarray
    bias_instability_min: np.ndarray
    tau_min_s: np.ndarray
    fit_rms: np.ndarray

    def model_adev(self, tau_s: np.ndarray) -> np.ndarray:
        """(m, d) Allan deviation of the fitted model at tau_s (m,)."""
        t = np.asarray(tau_s, dtype=float)[:, None]
        out: np.ndarray = np.sqrt(self.white**2 / t + FLICKER * self.bias_instability**2 + self.random_walk**2 * t / 3.0)
        return out


def _segments(t_ns: np.ndarray) -> tuple[list[tuple[int, int]], float, int]:
    """Gap-free runs [a, b) of stamps, the nominal rate (Hz) and the number of gaps."""
    dt = np.diff(t_ns)
    if dt.size == 0:
        raise DataError("Allan variance needs more than one sample")
    nominal = float(np.median(dt))
    if nominal <= 0:
        raise DataError("Allan variance: stamps do not increase")
    gaps = np.flatnonzero((dt > 1.5 * nominal) | (dt <= 0))
    bounds = np.concatenate(([0], gaps + 1, [t_ns.shape[0]]))
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a], 1e9 / nominal, int(gaps.size)


def _edf_white(n: np.ndarray, m: np.ndarray) -> np.ndarray:
    """EDF of the overlapping estimator, white frequency noise, n phase points (HAB 1981)."""
    n = n.astype(float)
    m = m.astype(float)
    out: np.ndarray = np.maximum((3.0 * (n - 1) / (2.0 * m) - 2.0 * (n - 2) / n) * 4.0 * m**2 / (4.0 * m**2 + 5.0), 1.0)
    return out


def _edf_flicker(n: np.ndarray, m: np.ndarray) -> np.ndarray:
    n = n.astype(float)
    m = m.astype(float)
    one = 2.0 * (n - 2) ** 2 / (2.3 * n - 4.9)
    many = 5.0 * n**2 / (4.0 * m * (n + 3.0 * m))
    out: np.ndarray = np.maximum(np.where(m == 1, one, many), 1.0)
    return out


def _edf_rw(n: np.ndarray, m: np.ndarray) -> np.ndarray:
    n = n.astype(float)
    m = m.astype(float)
    out: np.ndarray = np.maximum((n - 2) / m * ((n - 1) ** 2 - 3.0 * m * (n - 1) + 4.0 * m**2) / (n - 3) ** 2, 1.0)
    return out


def allan_deviation(
    x: np.ndarray,
    rate_hz: float,
    *,
    segments: list[tuple[int, int]] | None = None,
    n_taus: int = 60,
    max_tau_fraction: float = 0.25,
) -> AllanCurve:
    """Overlapping Allan deviation of x (n,) or (n, d) at log-spaced cluster sizes.

    Args:
        x: rate samples (any unit u); per axis in columns.
        rate_hz: sample rate.
        segments: gap-free index runs [a, b) to pool (default: one run).
        n_taus: number of log-spaced cluster sizes (duplicates after rounding removed).
        max_tau_fraction: largest tau as a fraction of the longest segment.

    Returns:
        AllanCurve with adev (m, d) in u.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    n_all = x.shape[0]
    if segments is None:
        segments = [(0, n_all)]
    longest = max(b - a for a, b in segments)
    if longest < 8:
        raise DataError(f"Allan variance needs at least 8 contiguous samples, got {longest}")
    tau0 = 1.0 / rate_hz
    m_max = max(1, int(longest * max_tau_fraction))
    ms = np.unique(np.round(np.logspace(0.0, math.log10(m_max), n_taus)).astype(np.int64))
    sums = np.zeros((ms.shape[0], x.shape[1]))
    terms = np.zeros(ms.shape[0], dtype=np.int64)
    edf = np.zeros(ms.shape[0])
    for a, b in segments:
        seg = x[a:b] - x[a:b].mean(axis=0)  # the mean does not change avar; this keeps the sums small
        theta = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(seg, axis=0) * tau0])
        n_phase = theta.shape[0]
        buf = np.empty_like(theta)
        for k, m in enumerate(ms):
            cnt = n_phase - 2 * m
            if cnt <= 0:
                continue
            d2 = buf[:cnt]  # theta_{j+2m} - 2 theta_{j+m} + theta_j, in place (no temporaries)
            np.subtract(theta[2 * m :], theta[m : m + cnt], out=d2)
            d2 -= theta[m : m + cnt]
            d2 += theta[:cnt]
            sums[k] += np.einsum("ij,ij->j", d2, d2)
            terms[k] += cnt
            edf[k] += float(_edf_white(np.array([n_phase]), np.array([m]))[0])
    ok = terms > 0
    tau = ms[ok] * tau0
    avar = sums[ok] / (2.0 * tau[:, None] ** 2 * terms[ok][:, None])
    return AllanCurve(
        tau_s=tau,
        adev=np.sqrt(avar),
        n_terms=terms[ok],
        edf=edf[ok],
        rate_hz=float(rate_hz),
        n_samples=int(n_all),
        duration_s=float(n_all * tau0),
    )


def _slope_reading(tau: np.ndarray, adev: np.ndarray, edf: np.ndarray, slope: float, at_tau: float) -> float:
    """adev at ``at_tau`` of the line of fixed log-log ``slope`` through the part of the curve
    whose local slope is within +-0.1 of it, points weighted by their edf (NaN if none)."""
    lt, la = np.log10(tau), np.log10(adev)
    local = np.gradient(la, lt) if lt.size >= 3 else np.full(lt.shape, np.nan)
    sel = np.abs(local - slope) <= 0.1
    if np.count_nonzero(sel) < 2:
        return math.nan
    c = float(np.average(la[sel] - slope * lt[sel], weights=edf[sel]))
    return float(10.0 ** (c + slope * math.log10(at_tau)))


def fit_noise_model(curve: AllanCurve, *, min_terms: int = 2, iterations: int = 6) -> NoiseParameters:
    """Fit N, B, K to each axis of ``curve`` (weighted NNLS in variance space) and take the
    graphical IEEE-952 readings.  Taus with fewer than ``min_terms`` pooled terms are skipped."""
    use = curve.n_terms >= min_terms
    tau = curve.tau_s[use]
    avar = curve.adev[use] ** 2
    n_phase = np.full(tau.shape, curve.n_samples + 1)
    m = np.round(tau * curve.rate_hz).astype(np.int64)
    edf_w, edf_f, edf_r = _edf_white(n_phase, m), _edf_flicker(n_phase, m), _edf_rw(n_phase, m)
    X = np.column_stack([1.0 / tau, np.ones_like(tau), tau])
    d = avar.shape[1]
    out = {k: np.zeros(d) for k in ("N", "B", "K", "Ns", "Ks", "Bm", "tm", "rms")}
    for j in range(d):
        y = avar[:, j]
        model = np.maximum(y, 1e-300)  # first pass: weights from the estimate, white-noise edf
        edf = edf_w
        for _ in range(iterations):
            sig = np.sqrt(2.0 / edf) * model  # sigma of avar_hat
            coef, _ = nnls(X / sig[:, None], y / sig)
            parts = X * coef
            model = np.maximum(parts.sum(axis=1), 1e-300)
            frac = parts / model[:, None]
            edf = 1.0 / (frac[:, 0] / edf_w + frac[:, 1] / edf_f + frac[:, 2] / edf_r)
        out["N"][j] = math.sqrt(coef[0])
        out["B"][j] = math.sqrt(coef[1] / FLICKER)
        out["K"][j] = math.sqrt(3.0 * coef[2])
        ad = curve.adev[:, j]
        out["Ns"][j] = _slope_reading(curve.tau_s, ad, curve.edf, -0.5, 1.0)
        out["Ks"][j] = _slope_reading(curve.tau_s, ad, curve.edf, 0.5, 3.0)
        # the minimum over taus whose estimate is reliable (white-noise edf >= 30): the noisy
        # last points of a curve dip below the true floor and would bias B low
        reliable = curve.edf >= 30.0
        if not np.any(reliable):
            reliable = np.ones_like(reliable)
        k = int(np.argmin(np.where(reliable, ad, np.inf)))
        out["Bm"][j] = float(ad[k] / B_FACTOR)
        out["tm"][j] = float(curve.tau_s[k])
        out["rms"][j] = float(np.sqrt(np.mean((0.5 * np.log10(model / y)) ** 2)))
    return NoiseParameters(
        white=out["N"],
        bias_instability=out["B"],
        random_walk=out["K"],
        white_slope=out["Ns"],
        random_walk_slope=out["Ks"],
        bias_instability_min=out["Bm"],
        tau_min_s=out["tm"],
        fit_rms=out["rms"],
    )


@dataclass(frozen=True, eq=False)
class ImuNoiseReport:
    """Allan analysis of both sensors of a static IMU recording (axes x, y, z)."""

    gyro_curve: AllanCurve
    accel_curve: AllanCurve
    gyro: NoiseParameters
    accel: NoiseParameters
    topic: str
    n_gaps: int
    warnings: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    def to_config_fragment(self) -> dict[str, Any]:
        """``{kls_fusion: {ros__parameters: {imu: {...}}}}``: the largest value over the three
        axes of each parameter (a conservative prior for all axes).  Parameters the recording
        did not resolve (fitted as 0, e.g. K in a short recording) are left out, so the
        config keeps its value."""
        imu: dict[str, dict[str, float]] = {}
        for prefix, p in (("gyro", self.gyro), ("accel", self.accel)):
            for key, values in (
                ("noise_density", p.white),
                ("bias_random_walk", p.random_walk),
                ("bias_instability", p.bias_instability),
            ):
                v = float(np.max(values))
                if v > 0.0 and math.isfinite(v):
                    imu.setdefault(prefix, {})[key] = v
        return {"kls_fusion": {"ros__parameters": {"imu": imu}}}

    def summary_lines(self) -> list[str]:
        """Per axis: N, B, K (fit) and the graphical readings."""
        lines = [
            f"{self.topic}: {self.gyro_curve.n_samples} samples at {self.gyro_curve.rate_hz:.1f} Hz, "
            f"{self.gyro_curve.duration_s / 60.0:.1f} min, {self.n_gaps} gaps"
        ]
        for name, p, u in (("gyro", self.gyro, ("rad/s/sqrt(Hz)", "rad/s", "rad/s^2/sqrt(Hz)")),
                           ("accel", self.accel, ("m/s^2/sqrt(Hz)", "m/s^2", "m/s^3/sqrt(Hz)"))):
            for i, ax in enumerate("xyz"):
                lines.append(
                    f"{name} {ax}: N {p.white[i]:.4g} {u[0]}  B {p.bias_instability[i]:.4g} {u[1]}  "
                    f"K {p.random_walk[i]:.4g} {u[2]}   (slopes: N {p.white_slope[i]:.4g}, "
                    f"K {p.random_walk_slope[i]:.4g}; min/0.664 {p.bias_instability_min[i]:.4g} "
                    f"at {p.tau_min_s[i]:.3g} s)"
                )
        lines += [f"warning: {w}" for w in self.warnings]
        return lines


def analyze_imu_noise(
    imu: ImuSamples,
    *,
    topic: str = "/imu/data",
    min_duration_s: float = 30.0,
    n_taus: int = 60,
    max_static_rate: float = 0.01,
) -> ImuNoiseReport:
    """Allan curves and noise parameters of gyro and accelerometer of a static recording.

    Raises DataError (naming ``topic``) for fewer than ``min_duration_s`` seconds; warns when
    the mean rate exceeds ``max_static_rate`` rad/s (the IMU was not static: a rotating head,
    a moving platform) or the recording is shorter than 20 min (K and B unreliable).
    """
    if len(imu) < 8:
        raise DataError(f"topic {topic}: only {len(imu)} IMU samples, the Allan variance needs a long static recording")
    order = np.argsort(imu.t_ns, kind="stable")
    t = imu.t_ns[order]
    keep = np.ones(t.shape[0], dtype=bool)
    keep[1:] = t[1:] != t[:-1]
    t = t[keep]
    gyro = imu.gyro[order][keep]
    accel = imu.accel[order][keep]
    duration = (t[-1] - t[0]) * 1e-9
    if duration < min_duration_s:
        raise DataError(
            f"topic {topic}: {duration:.1f} s of IMU data, the Allan variance needs at least {min_duration_s:.0f} s "
            f"(hours for the rate random walk)"
        )
    segs, rate, n_gaps = _segments(t)
    warnings: list[str] = []
    if duration < 1200.0:
        warnings.append(
            f"only {duration / 60.0:.1f} min of data: bias instability and rate random walk are "
            f"unreliable (record >= 2 h)"
        )
    mean_rate = float(np.max(np.abs(gyro.mean(axis=0))))
    if mean_rate > max_static_rate:
        warnings.append(
            f"mean angular rate {math.degrees(mean_rate):.2f} deg/s on {topic}: the IMU was not static "
            f"(rotating head or moving platform); the curves include that motion"
        )
    if n_gaps:
        warnings.append(f"{n_gaps} gaps in the stamps of {topic}: the segments are pooled")
    gc = allan_deviation(gyro, rate, segments=segs, n_taus=n_taus)
    ac = allan_deviation(accel, rate, segments=segs, n_taus=n_taus)
    return ImuNoiseReport(
        gyro_curve=gc,
        accel_curve=ac,
        gyro=fit_noise_model(gc),
        accel=fit_noise_model(ac),
        topic=topic,
        n_gaps=n_gaps,
        warnings=tuple(warnings),
    )
