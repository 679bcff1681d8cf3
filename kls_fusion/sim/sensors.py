"""Sensor error models: MEMS IMU, RTK GNSS, encoder and the line scanner's pulse pattern.

IMU (MATH.md eq. 2.4): physical sample times t_k on the IMU clock grid, header stamp
``s_k = t_k + delay``;

    f~(s_k)     = (I + S_f) f(t_k) + b_f(t_k) + e_f,     e_f ~ N(0, (N_f sqrt(rate))^2)
    omega~(s_k) = (I + S_w) omega(t_k) + b_w(t_k) + e_w

with constant diagonal scale factors S (several hundred ppm), biases b(t) = turn-on
bias + random walk (rate random walk K) + first-order Gauss-Markov (bias instability B,
correlation time ``bias_instability_tau_s``), stored piecewise linear on a 10 Hz grid (the
truth is exactly that piecewise-linear function).

GNSS: RTK fixes of the antenna, noise = white + first-order Gauss-Markov (correlated, tau
60-300 s); float periods add a larger Gauss-Markov error and report a larger covariance;
outages drop the fixes.  :class:`GnssErrorModel` (:func:`draw_gnss_model_errors`) adds the
models of the randomized variants: white, Gauss-Markov of a given correlation time,
multipath bursts (a fast Gauss-Markov error of dm size while the receiver still reports a fix
with a slightly larger covariance) and float periods, alone or mixed.  NavSatStatus has no RTK flag: fixed fixes carry status 2 (GBAS),
float ones ``float_status`` (2 or 1) - only the covariance tells them apart.

Scanner: a vertical line scanner (polygon mirror) sweeping elevation from ``el_min`` to
``el_max`` in the scanner x-z plane at ``line_rate_hz``; each pulse its own time.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

# ----------------------------------------------------------------------------------- IMU


@dataclass(frozen=True)
class ImuErrorSpec:
    """Low-cost MEMS IMU error parameters (Allan-variance form, IEEE 952).

    ``*_noise_density``: white noise N (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)); defaults: gyro
    ARW 0.2 deg/sqrt(h), accel VRW 0.05 m/s/sqrt(h).  ``*_bias_random_walk``: rate random
    walk K (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)).  ``*_bias_instability``: B (rad/s, m/s^2),
    simulated as a Gauss-Markov process of that sigma and ``bias_instability_tau_s``.
    ``*_turn_on_sigma``: sigma of the constant turn-on bias.  ``scale_ppm``: the range
    the per-axis |scale factor| is drawn from (random sign).  ``delay_s``: header stamp
    minus physical sample time.  ``noise_free``: no white noise, biases, scale (delay kept).
    ``scale_sigma_ppm`` > 0: the scale factors are drawn normal with this sigma (truncated at
    2.5 sigma) instead of from the ``scale_ppm`` range.
    """

    gyro_noise_density: float = np.radians(0.2) / 60.0  # 5.8e-5 rad/s/sqrt(Hz)
    accel_noise_density: float = 0.05 / 60.0  # 8.3e-4 m/s^2/sqrt(Hz)
    gyro_bias_random_walk: float = 5.0e-6
    accel_bias_random_walk: float = 5.0e-5
    gyro_bias_instability: float = np.radians(4.0) / 3600.0  # 4 deg/h
    accel_bias_instability: float = 3.0e-4  # ~30 micro-g
    bias_instability_tau_s: float = 100.0
    gyro_turn_on_sigma: float = 2.0e-3  # ~0.11 deg/s
    accel_turn_on_sigma: float = 0.03  # ~3 mg
    scale_ppm: tuple[float, float] = (300.0, 800.0)
    delay_s: float = 0.003
    noise_free: bool = False
    bias_rate_hz: float = 10.0
    scale_sigma_ppm: float = 0.0


@dataclass(frozen=True, eq=False)
class ImuErrors:
    """A realization of the IMU errors over a run.

    scale_gyro, scale_accel: (3,) dimensionless (1e-6 = 1 ppm); bias_t: (m,) s knot times of
    the piecewise-linear biases gyro_bias (m, 3) rad/s and accel_bias (m, 3) m/s^2
    (turn-on bias included); delay_s: stamp minus physical time.
    """

    scale_gyro: np.ndarray
    scale_accel: np.ndarray
    bias_t: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    turn_on_gyro: np.ndarray
    turn_on_accel: np.ndarray
    delay_s: float
    spec: ImuErrorSpec = field(default_factory=ImuErrorSpec)

    def bias_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gyro (n, 3), accel (n, 3)) biases at physical times t (n,) s."""
        t = np.asarray(t, dtype=float)
        bg = np.stack([np.interp(t, self.bias_t, self.gyro_bias[:, i]) for i in range(3)], axis=1)
        ba = np.stack([np.interp(t, self.bias_t, self.accel_bias[:, i]) for i in range(3)], axis=1)
        return bg, ba

    def apply(self, t: np.ndarray, f: np.ndarray, w: np.ndarray, rate_hz: float,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Measured (gyro, accel) from true (f, w) (n, 3) at physical times t (n,)."""
        if self.spec.noise_free:
            return w.copy(), f.copy()
        bg, ba = self.bias_at(t)
        n = t.shape[0]
        e_w = rng.normal(size=(n, 3)) * (self.spec.gyro_noise_density * np.sqrt(rate_hz))
        e_f = rng.normal(size=(n, 3)) * (self.spec.accel_noise_density * np.sqrt(rate_hz))
        gyro = w * (1.0 + self.scale_gyro) + bg + e_w
        accel = f * (1.0 + self.scale_accel) + ba + e_f
        return gyro, accel


def _gauss_markov(rng: np.random.Generator, n: int, sigma: float, tau: float, dt: float, dims: int) -> np.ndarray:
    """Stationary first-order Gauss-Markov samples (n, dims), std sigma, correlation time tau."""
    phi = np.exp(-dt / tau)
    e = rng.normal(size=(n, dims)) * sigma * np.sqrt(1.0 - phi * phi)
    e[0] = rng.normal(size=dims) * sigma
    return lfilter([1.0], [1.0, -phi], e, axis=0)


def truncated_normal(rng: np.random.Generator, size: int | tuple[int, ...], limit: float = 2.5) -> np.ndarray:
    """Standard normal samples of shape ``size`` with |x| <= limit (redrawn beyond)."""
    x = rng.normal(size=size)
    bad = np.abs(x) > limit
    while bad.any():
        x[bad] = rng.normal(size=int(bad.sum()))
        bad = np.abs(x) > limit
    return x


def draw_imu_errors(spec: ImuErrorSpec, t_end: float, rng: np.random.Generator) -> ImuErrors:
    """Draw scale factors, turn-on biases and bias processes on [-2, t_end + 2] s."""
    dt = 1.0 / spec.bias_rate_hz
    bias_t = np.arange(-2.0, t_end + 2.0 + dt, dt)
    m = bias_t.size
    lo, hi = spec.scale_ppm
    sg = rng.uniform(lo, hi, 3) * rng.choice([-1.0, 1.0], 3) * 1e-6
    sa = rng.uniform(lo, hi, 3) * rng.choice([-1.0, 1.0], 3) * 1e-6
    tg = rng.normal(size=3) * spec.gyro_turn_on_sigma
    ta = rng.normal(size=3) * spec.accel_turn_on_sigma
    rw_g = np.cumsum(rng.normal(size=(m, 3)), axis=0) * spec.gyro_bias_random_walk * np.sqrt(dt)
    rw_a = np.cumsum(rng.normal(size=(m, 3)), axis=0) * spec.accel_bias_random_walk * np.sqrt(dt)
    i0 = int(np.searchsorted(bias_t, 0.0))
    rw_g -= rw_g[i0]
    rw_a -= rw_a[i0]
    gm_g = _gauss_markov(rng, m, spec.gyro_bias_instability, spec.bias_instability_tau_s, dt, 3)
    gm_a = _gauss_markov(rng, m, spec.accel_bias_instability, spec.bias_instability_tau_s, dt, 3)
    if spec.scale_sigma_ppm > 0:
        sg = truncated_normal(rng, 3) * spec.scale_sigma_ppm * 1e-6
        sa = truncated_normal(rng, 3) * spec.scale_sigma_ppm * 1e-6
    if spec.noise_free:
        sg = sa = tg = ta = np.zeros(3)
        rw_g = rw_a = gm_g = gm_a = np.zeros((m, 3))
    return ImuErrors(
        scale_gyro=sg, scale_accel=sa, bias_t=bias_t,
        gyro_bias=tg + rw_g + gm_g, accel_bias=ta + rw_a + gm_a,
        turn_on_gyro=tg, turn_on_accel=ta, delay_s=float(spec.delay_s), spec=spec,
    )


# ----------------------------------------------------------------------------------- GNSS


@dataclass(frozen=True)
class GnssSpec:
    """RTK GNSS error model (ENU metres).

    sigma_h / sigma_v: total 1-sigma of fixed epochs per horizontal axis / vertical;
    ``correlated_fraction`` of the variance is Gauss-Markov with ``tau_s``, the rest white.
    Float periods: Gauss-Markov error sigma ``float_sigma_h/v`` (tau ``float_tau_s``) on top.
    The reported covariance is diag(sigma_e^2, sigma_n^2, sigma_u^2) of the current mode
    times a slowly varying factor (0.85-1.15).  ``latency_s``: log time minus stamp.
    """

    rate_hz: float = 7.0
    sigma_h: float = 0.015
    sigma_v: float = 0.03
    correlated_fraction: float = 0.7
    tau_s: float = 120.0
    float_sigma_h: float = 0.2
    float_sigma_v: float = 0.3
    float_tau_s: float = 20.0
    float_status: int = 2
    latency_s: float = 0.06
    cov_type: int = 2  # DIAGONAL_KNOWN


@dataclass(frozen=True, eq=False)
class GnssErrors:
    """Errors at the GNSS epochs: t (k,) s; error (k, 3) ENU m; sigma (k, 3) reported 1-sigma;
    floating (k,) bool; published (k,) bool (False inside outages); multipath (k,) bool inside
    a multipath burst; correlated (k, 3) m the Gauss-Markov part of the fixed-epoch error
    (``tau_s`` of the model); None when not separated."""

    t: np.ndarray
    error: np.ndarray
    sigma: np.ndarray
    floating: np.ndarray
    published: np.ndarray
    multipath: np.ndarray | None = None
    correlated: np.ndarray | None = None


def _in_periods(t: np.ndarray, periods: list[tuple[float, float]]) -> np.ndarray:
    mask = np.zeros(t.shape, dtype=bool)
    for start, length in periods:
        mask |= (t >= start) & (t < start + length)
    return mask


def draw_gnss_errors(spec: GnssSpec, t: np.ndarray, floats: list[tuple[float, float]],
                     outages: list[tuple[float, float]], rng: np.random.Generator) -> GnssErrors:
    """GNSS errors at epochs t (k,) s (uniform spacing 1/rate)."""
    k = t.size
    dt = 1.0 / spec.rate_hz
    sig = np.array([spec.sigma_h, spec.sigma_h, spec.sigma_v])
    c = spec.correlated_fraction
    white = rng.normal(size=(k, 3)) * sig * np.sqrt(1.0 - c)
    gm = _gauss_markov(rng, k, 1.0, spec.tau_s, dt, 3) * sig * np.sqrt(c)
    fsig = np.array([spec.float_sigma_h, spec.float_sigma_h, spec.float_sigma_v])
    gm_float = _gauss_markov(rng, k, 1.0, spec.float_tau_s, dt, 3) * fsig
    floating = _in_periods(t, floats)
    error = white + gm + np.where(floating[:, None], gm_float, 0.0)
    factor = 1.0 + 0.15 * np.tanh(_gauss_markov(rng, k, 1.0, 30.0, dt, 1))
    sigma = np.where(floating[:, None], np.sqrt(sig**2 + fsig**2), sig) * factor
    published = ~_in_periods(t, outages)
    return GnssErrors(t=t, error=error, sigma=sigma, floating=floating, published=published)


GNSS_MODELS = ("rtk", "white", "gauss_markov", "multipath", "float", "mixed")


@dataclass(frozen=True)
class GnssErrorModel:
    """A GNSS error model of a run (ENU metres, seconds); ``kind`` one of :data:`GNSS_MODELS`.

    Fixed epochs: error = white (variance fraction 1 - ``correlated_fraction``) + first-order
    Gauss-Markov (``correlated_fraction``, correlation time ``tau_s``), total 1-sigma
    ``sigma_h`` per horizontal axis / ``sigma_v``; the receiver reports these sigmas times a
    slowly varying factor (0.85-1.15).  ``bursts``: multipath bursts (start s, length s,
    horizontal 1-sigma m): a Gauss-Markov error (``multipath_tau_s``; vertical 1.5 times the
    horizontal) under a raised-cosine envelope (1 s ramps); the status stays fixed and the
    reported sigma grows by only half the envelope (a receiver does not see its multipath).
    ``floats``: float periods (start s, length s): a Gauss-Markov error ``float_sigma_h/v``
    (``float_tau_s``) on top, reported sigma sqrt(sigma^2 + float_sigma^2), status
    ``float_status``.  ``kind`` "rtk" is :class:`GnssSpec`'s model (the nominal variant).
    """

    kind: str = "rtk"
    sigma_h: float = 0.015
    sigma_v: float = 0.03
    correlated_fraction: float = 0.7
    tau_s: float = 120.0
    bursts: tuple[tuple[float, float, float], ...] = ()
    multipath_tau_s: float = 2.0
    floats: tuple[tuple[float, float], ...] = ()
    float_sigma_h: float = 0.2
    float_sigma_v: float = 0.3
    float_tau_s: float = 20.0
    float_status: int = 2

    def to_dict(self) -> dict[str, object]:
        """Plain-YAML form (truth/calibration.yaml)."""
        return {
            "model": self.kind, "sigma_h": float(self.sigma_h), "sigma_v": float(self.sigma_v),
            "correlated_fraction": float(self.correlated_fraction), "tau_s": float(self.tau_s),
            "multipath_bursts": [[float(v) for v in b] for b in self.bursts],
            "multipath_tau_s": float(self.multipath_tau_s),
            "model_float_periods": [[float(v) for v in f] for f in self.floats],
            "float_sigma_h": float(self.float_sigma_h), "float_sigma_v": float(self.float_sigma_v),
            "float_tau_s": float(self.float_tau_s), "float_status": int(self.float_status),
        }


def _burst_envelope(t: np.ndarray, bursts: tuple[tuple[float, float, float], ...], ramp: float = 1.0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(envelope (k,) in [0, 1], horizontal sigma (k,) m) of the multipath bursts at t."""
    env = np.zeros(t.shape)
    amp = np.zeros(t.shape)
    for start, length, sig in bursts:
        u = t - start
        r = min(ramp, 0.5 * length)
        w = np.clip(np.minimum(u, length - u) / r, 0.0, 1.0)
        w = np.sin(0.5 * np.pi * w) ** 2
        amp = np.where(w > env, sig, amp)
        env = np.maximum(env, w)
    return env, amp


def draw_gnss_model_errors(model: GnssErrorModel, rate_hz: float, t: np.ndarray, floats: list[tuple[float, float]],
                           outages: list[tuple[float, float]], rng: np.random.Generator) -> GnssErrors:
    """GNSS errors of ``model`` at epochs t (k,) s (uniform spacing 1/rate_hz).

    ``floats``: the float periods of the run (the model's own, already clipped to the run,
    and any given explicitly); ``outages``: epochs not published.
    """
    k = t.size
    dt = 1.0 / rate_hz
    sig = np.array([model.sigma_h, model.sigma_h, model.sigma_v])
    c = float(np.clip(model.correlated_fraction, 0.0, 1.0))
    white = rng.normal(size=(k, 3)) * sig * np.sqrt(1.0 - c)
    correlated = _gauss_markov(rng, k, 1.0, model.tau_s, dt, 3) * sig * np.sqrt(c)
    fsig = np.array([model.float_sigma_h, model.float_sigma_h, model.float_sigma_v])
    gm_float = _gauss_markov(rng, k, 1.0, model.float_tau_s, dt, 3) * fsig
    gm_burst = _gauss_markov(rng, k, 1.0, model.multipath_tau_s, dt, 3) * np.array([1.0, 1.0, 1.5])
    factor = 1.0 + 0.15 * np.tanh(_gauss_markov(rng, k, 1.0, 30.0, dt, 1))
    floating = _in_periods(t, floats)
    env, amp = _burst_envelope(t, model.bursts)
    burst = env[:, None] * amp[:, None] * gm_burst
    error = white + correlated + burst + np.where(floating[:, None], gm_float, 0.0)
    reported = np.where(floating[:, None], np.sqrt(sig**2 + fsig**2), sig) * (1.0 + 0.5 * env)[:, None]
    return GnssErrors(t=t, error=error, sigma=reported * factor, floating=floating,
                      published=~_in_periods(t, outages), multipath=env > 0.0, correlated=correlated)


# ----------------------------------------------------------------------------------- scanner


@dataclass(frozen=True)
class ScannerSpec:
    """Line scanner: pulses at ``pulse_rate_hz``, lines at about ``line_rate_hz`` (an integer
    number of pulses per line), elevation el_min..el_max deg in the scanner x-z plane,
    ``range_noise`` m 1-sigma along the ray, returns within [min_range, max_range] m."""

    pulse_rate_hz: float = 500_000.0
    line_rate_hz: float = 120.0
    el_min_deg: float = -40.0
    el_max_deg: float = 60.0
    range_noise: float = 0.005
    min_range: float = 1.0
    max_range: float = 150.0
    message_rate_hz: float = 20.0

    @property
    def pulses_per_line(self) -> int:
        return max(2, int(round(self.pulse_rate_hz / self.line_rate_hz)))


def pulse_window(spec: ScannerSpec, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Pulses with relative time in [t0_ns, t1_ns) (ns from the start of the run).

    Returns (t_ns (n,) int64 relative, elevation (n,) rad).  Pulse j fires at
    round(j 1e9 / pulse_rate) ns; elevation (i + 0.5)/N of the way from el_min to el_max
    with i = j mod N (N pulses per line).
    """
    dt = 1e9 / spec.pulse_rate_hz
    j0 = max(0, int(np.floor(t0_ns / dt)) - 1)
    j1 = int(np.ceil(t1_ns / dt)) + 1
    j = np.arange(j0, j1, dtype=np.int64)
    t = np.round(j * dt).astype(np.int64)
    keep = (t >= t0_ns) & (t < t1_ns)
    j, t = j[keep], t[keep]
    N = spec.pulses_per_line
    frac = ((j % N).astype(float) + 0.5) / N
    el = np.radians(spec.el_min_deg + (spec.el_max_deg - spec.el_min_deg) * frac)
    return t, el


def scanner_directions(el: np.ndarray) -> np.ndarray:
    """Unit ray directions (n, 3) in the scanner frame: profile in the x-z plane."""
    return np.stack([np.cos(el), np.zeros_like(el), np.sin(el)], axis=1)


def intensities(albedo: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Reflectance-like intensity (n,) float32: 1000 albedo |cos(incidence)| with 5 % speckle."""
    speckle = 1.0 + 0.05 * rng.normal(size=albedo.shape)
    return (1000.0 * albedo * np.abs(cos_incidence) * np.clip(speckle, 0.5, 1.5)).astype(np.float32)
