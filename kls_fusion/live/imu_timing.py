"""Online IMU delay and gyro-z scale from the rotating head's reversals (encoder vs gyroscope).

The head turns about the base z axis; the encoder reports its angle theta(t) with correct
stamps, the gyroscope's z axis sees ``omega_z~(s) = A (theta_dot(s - delay) + omega_base_z(s - delay)) + b_z``
(``s`` the IMU stamp, ``A = 1 + S_z`` the scale factor; A also contains cos(tilt) of the
gyro z axis w.r.t. the rotation axis, which is the factor the live engine must undo for
rotations about that axis).  The head's rate jumps by 2 x 150 deg/s in under a second at a
reversal, so a delay error d leaves ``A d theta_ddot`` in the residual: a pulse of about
10 rad/s^2 x d (0.03 rad/s for 3 ms) over the ramp.

The base's own yaw rate ``omega_base_z`` is unknown and as large as that pulse in the same
frequency band on a bicycle: measured on the simulated bike, 0.03 rad/s RMS (the sway of
the rider at ~0.6 Hz, frame vibration up to 3.5 Hz, the lean-in of curves), which moved
the single-reversal delay estimates by -15 .. +10 ms (and the scale by +-2 %) when it was
modelled as a quadratic polynomial over the window; the fusion of the two reversals that
passed the scale gate gave 8.9 ms for a true 3 ms.  Removing the true base rate gives
3.00 +- 0.015 ms, so the base motion is the whole error.  It is not observable from the
gyro's x/y axes (regressing on the base roll/pitch rates did not help), but it is observed
directly wherever the head turns at a constant rate: there ``omega_z~ - theta_dot`` is the
base rate (plus bias) whatever the delay.  The fit therefore treats it as coloured noise:

1. the gyro z and the model are averaged into bins of ``bin_s`` (20 ms; the base rate and
   the reversal pulse lie below 5 Hz);
2. an autoregressive model of order ``ar_order_s / bin_s`` (default 0.48 s) is fitted by
   least squares to ``omega_z~ - theta_dot_enc`` on the bins where the head's acceleration
   is zero (and a quadratic trend), i.e. to the base rate itself, from the same window;
3. gyro, encoder-rate regressor and trend are whitened with that filter and ``A``,
   ``delay`` and the quadratic trend (base yaw rate + bias) fitted by generalized least
   squares: a grid search over the delay on the whitened residual sum of squares,
   refined by a parabola, A and the trend by linear least squares at each candidate.

Measured on the simulated bike (/work/data/bike, 515 s, 34 reversals, true delay 3 ms,
``half_window_s`` 3.5): single-reversal errors 0.80 ms RMS with honest formal sigmas
(RMS of error/sigma 1.01), inverse-variance mean +0.04 +- 0.13 ms; before (white noise,
+-1.6 s windows) 5.2 ms RMS with sigmas ~20x too small.  On the simulated car 0.27 ms RMS
(before: mostly rejected by the scale gate, fused 3.27 ms).  Tried and dropped: the same
fit on the integrated gyro (angle domain: better against a pure sway sinusoid, worse on
the simulator's bike and car), a cubic-spline base-rate trend with 1.5-3 s knots (absorbs
the reversal pulse: 2-4x worse), regressing the base rate on the base roll/pitch rates
from gyro x/y (no gain).  Where too few constant-rate bins exist for the AR model, its
order is lowered, down to the white model (order 0).

What a rotation pattern makes observable: reversals -> delay and A (and not the bias:
it is absorbed with the base rate); a constant rate without reversals -> neither (the
delay shifts nothing, the scale mixes with the bias); no rotation -> nothing.  So the
estimator only reports after a reversal and the engine keeps the configured prior
(``imu.delay_s``, no scale correction) until then.  The scale from one reversal stays
coarse (on the bike +-2 %, with a formal sigma that says so); the engine estimates it as
a smoother state and uses only the delay from here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

NS = 1_000_000_000


@dataclass(frozen=True)
class TimingEstimate:
    """Delay (s, stamp minus physical time) and gyro z scale factor ``A = 1 + S_z`` with 1-sigma."""

    delay_s: float
    delay_sigma_s: float
    gyro_z_scale: float
    gyro_z_scale_sigma: float
    n_reversals: int
    t_ns: int  # time of the (last) reversal used


def _bin_average(t: np.ndarray, h: float) -> tuple[np.ndarray, Any]:
    """Uniform time bins of width h over t (n,) s: (bin index per sample (n,), averaging
    matrix (m, n) sparse, rows sum to one; an empty bin averages the nearest full bins' samples)."""
    from scipy.sparse import csr_matrix

    k = np.floor((t - t[0]) / h).astype(np.int64)
    m = int(k[-1]) + 1
    counts = np.bincount(k, minlength=m).astype(float)
    rows, cols = [k], [np.arange(t.size)]
    full = np.flatnonzero(counts > 0)
    for e in np.flatnonzero(counts == 0).tolist():  # rare (dropped IMU samples): the nearest full bins' samples
        j = int(np.searchsorted(full, e))
        near = np.flatnonzero(np.isin(k, full[max(j - 1, 0): j + 1]))
        rows.append(np.full(near.size, e))
        cols.append(near)
    r, c = np.concatenate(rows), np.concatenate(cols)
    n_row = np.bincount(r, minlength=m).astype(float)
    avg = csr_matrix((1.0 / n_row[r], (r, c)), shape=(m, t.size))
    return k, avg


def _fit_ar(r: np.ndarray, quiet: np.ndarray, nuisance: np.ndarray, order: int) -> np.ndarray:
    """AR coefficients a (p,) of ``r_k = sum_j a_j r_(k-j) + nuisance_k . c + e_k`` by least
    squares over the rows whose lags all lie in ``quiet`` bins; the order is lowered until
    there are >= 6 rows per coefficient (empty: the white model)."""
    p = order
    while p > 0:
        ok = np.convolve(quiet.astype(float), np.ones(p + 1), mode="valid") > p + 0.5  # bins k-p..k quiet
        rows = np.flatnonzero(ok) + p
        if rows.size >= 6 * (p + nuisance.shape[1]):
            lags = np.stack([r[rows - j] for j in range(1, p + 1)], axis=1)
            coef, *_ = np.linalg.lstsq(np.column_stack([lags, nuisance[rows]]), r[rows], rcond=None)
            return np.asarray(coef[:p])
        p //= 2
    return np.zeros(0)


def fit_reversal(
    t_imu_s: np.ndarray,
    gyro_z: np.ndarray,
    t_enc_s: np.ndarray,
    theta: np.ndarray,
    *,
    max_delay_s: float = 0.02,
    step_s: float = 0.0005,
    bin_s: float = 0.02,
    ar_order_s: float = 0.48,
) -> TimingEstimate | None:
    """Fit delay and scale on one window around a reversal (generalized least squares, see the module doc).

    t_imu_s (n,) IMU stamps and gyro_z (n,) rad/s; t_enc_s (k,) encoder stamps and theta
    (k,) UNWRAPPED angle (rad); all times in seconds relative to a common epoch.  The window
    should reach well into the constant-rate stretches on both sides of the reversal (the
    base-rate noise model is fitted there; 3.5 s either side by default in
    :class:`ReversalCalibrator`).  ``bin_s``: averaging bin; ``ar_order_s``: memory of the
    base-rate AR model (0: white noise, the plain least squares fit).  Returns None when the
    window does not contain a usable reversal.
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import lfilter

    t_e = np.asarray(t_enc_s, dtype=float)
    th = np.asarray(theta, dtype=float)
    order = np.argsort(t_e)
    t_e, th = t_e[order], th[order]
    keep = np.concatenate([[True], np.diff(t_e) > 0])
    t_e, th = t_e[keep], th[keep]
    if t_e.size < 20:
        return None
    rate = CubicSpline(t_e, th).derivative()
    accel = rate.derivative()
    s = np.asarray(t_imu_s, dtype=float)
    w = np.asarray(gyro_z, dtype=float)
    srt = np.argsort(s, kind="stable")
    s, w = s[srt], w[srt]
    inside = (s - max_delay_s > t_e[0] + 0.05) & (s + max_delay_s < t_e[-1] - 0.05)
    s, w = s[inside], w[inside]
    if s.size < 50:
        return None
    r0 = rate(s)
    if r0.max() < 0.5 or r0.min() > -0.5:  # no sign change of a real rotation: no reversal
        return None
    h = max(bin_s, float(np.median(np.diff(s))))
    k, avg = _bin_average(s, h)
    nb = avg.shape[0]
    sb = avg @ s
    wb = avg @ w
    tau = sb - sb.mean()
    tau = tau / max(np.abs(tau).max(), 1e-9)
    trend = np.stack([np.ones(nb), tau, tau * tau], axis=1)  # base yaw rate + bias, slow part

    # the base-rate noise model, from the bins where the head's rate is constant (widened by
    # the candidate delays' shift of the encoder, max_delay_s, rounded up to whole bins)
    acc = np.abs(accel(s))
    acc_bin = np.zeros(nb)
    np.maximum.at(acc_bin, k, acc)
    quiet = (acc_bin < max(0.05 * float(acc.max()), 0.2)) & (np.bincount(k, minlength=nb) > 0)  # no filled bins
    for _ in range(int(np.ceil(max_delay_s / h))):
        quiet[1:] &= quiet[:-1].copy()
        quiet[:-1] &= quiet[1:].copy()
    p_max = int(round(ar_order_s / h))
    a = _fit_ar(wb - avg @ r0, quiet, trend, p_max) if p_max > 0 else np.zeros(0)
    p = a.size
    filt = np.concatenate([[1.0], -a])

    def white(x: np.ndarray) -> np.ndarray:
        return lfilter(filt, [1.0], x, axis=0)[p:]

    delays = np.arange(-max_delay_s, max_delay_s + 0.5 * step_s, step_s)
    enc = np.asarray(avg @ rate(s[:, None] - delays[None, :]))  # (nb, d)
    enc_f = white(enc)  # (nb - p, d)
    trend_f = white(trend)
    y_f = white(wb)
    nf = y_f.size
    # per candidate delay: y_f ~ A enc_f[:, i] + trend_f c; solve through the trend's projection
    q, _ = np.linalg.qr(trend_f)
    y_r = y_f - q @ (q.T @ y_f)
    e_r = enc_f - q @ (q.T @ enc_f)
    see = np.einsum("nd,nd->d", e_r, e_r)
    sey = e_r.T @ y_r
    rss = float(y_r @ y_r) - sey**2 / see
    i = int(np.argmin(rss))
    if i == 0 or i == delays.size - 1:
        return None  # minimum on the border: delay outside the search range or no signal
    y0, y1, y2 = rss[i - 1], rss[i], rss[i + 1]
    curv = (y0 - 2.0 * y1 + y2) / step_s**2  # d2 RSS / d delay^2
    if curv <= 0:
        return None
    delay = delays[i] + 0.5 * step_s * (y0 - y2) / (y0 - 2.0 * y1 + y2)
    x = white(np.asarray(avg @ rate(s - delay)))
    Xd = np.column_stack([x, trend_f])
    b, *_ = np.linalg.lstsq(Xd, y_f, rcond=None)
    dof = max(nf - Xd.shape[1] - 1, 1)
    sigma2 = float(np.sum((y_f - Xd @ b) ** 2) / dof)
    cov = sigma2 * np.linalg.inv(Xd.T @ Xd)
    return TimingEstimate(
        delay_s=float(delay),
        delay_sigma_s=float(max(np.sqrt(2.0 * sigma2 / curv), 2e-5)),
        gyro_z_scale=float(b[0]),
        gyro_z_scale_sigma=float(max(np.sqrt(cov[0, 0]), 2e-5)),
        n_reversals=1,
        t_ns=0,
    )


class _Ring:
    """Fixed-capacity ring of (t_ns int64, value float64) rows, oldest overwritten."""

    def __init__(self, capacity: int) -> None:
        self.t = np.zeros(capacity, dtype=np.int64)
        self.v = np.zeros(capacity, dtype=np.float64)
        self.n = 0
        self.i = 0
        self.cap = capacity

    def push(self, t_ns: int, value: float) -> None:
        self.t[self.i] = t_ns
        self.v[self.i] = value
        self.i = (self.i + 1) % self.cap
        self.n = min(self.n + 1, self.cap)

    def window(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray]:
        if self.n < self.cap:
            t, v = self.t[: self.n], self.v[: self.n]
        else:
            t = np.concatenate([self.t[self.i :], self.t[: self.i]])
            v = np.concatenate([self.v[self.i :], self.v[: self.i]])
        m = (t >= t0_ns) & (t <= t1_ns)
        return t[m], v[m]


class ReversalCalibrator:
    """Streams gyro z and encoder angles; after each reversal fits and fuses (delay, scale).

    ``add_imu`` / ``add_encoder`` take raw stamps (int64 ns) and raw values; ``poll()``
    returns a new fused :class:`TimingEstimate` once per analysed reversal (else None).
    A window is analysed ``half_window_s`` after its crossing (the base-rate noise model
    needs the constant-rate stretches on both sides).  Estimates whose scale is further
    from 1 than ``max_scale_error`` + 3 of their own sigmas (a broken fit), or further than
    5 sigma from the running fusion (after two), are rejected (``rejected``).  The fusion
    is the inverse-variance mean of the last 50 accepted reversals.  Memory is bounded by
    ``buffer_s`` of data (at least 2 x ``half_window_s`` + 1 s).
    """

    def __init__(
        self,
        *,
        imu_rate_hz: float = 400.0,
        half_window_s: float = 3.5,
        min_rate: float = 1.0,
        buffer_s: float = 9.0,
        max_delay_s: float = 0.02,
        max_scale_error: float = 0.003,
    ) -> None:
        self.half_window_ns = int(half_window_s * NS)
        buffer_s = max(buffer_s, 2.0 * half_window_s + 1.0)
        self.max_scale_error = max_scale_error
        self.min_rate = min_rate
        self.max_delay_s = max_delay_s
        self._imu = _Ring(int(buffer_s * max(imu_rate_hz, 50.0) * 1.5) + 16)
        self._enc = _Ring(int(buffer_s * 1000) + 16)
        self._last_t: int | None = None
        self._last_angle = 0.0
        self._unwrapped = 0.0
        self._sign = 0
        self._peak = 0.0
        self._pending: list[int] = []  # crossing times waiting for data after them
        self._estimates: list[TimingEstimate] = []
        self.fused: TimingEstimate | None = None
        self.rejected = 0
        self._new = False

    def add_imu(self, t_ns: int, gyro_z: float) -> None:
        self._imu.push(t_ns, gyro_z)

    def add_encoder(self, t_ns: int, angle: float) -> None:
        if self._last_t is not None:
            if t_ns <= self._last_t:
                return
            d = (angle - self._last_angle + np.pi) % (2.0 * np.pi) - np.pi
            rate = d / ((t_ns - self._last_t) / NS)
            self._unwrapped += d
            sign = 1 if rate > self.min_rate else (-1 if rate < -self.min_rate else 0)
            if sign != 0:
                if self._sign != 0 and sign != self._sign:
                    self._pending.append(t_ns)
                self._sign = sign
        self._last_t = t_ns
        self._last_angle = angle
        self._enc.push(t_ns, self._unwrapped)
        if self._pending and t_ns - self._pending[0] > self.half_window_ns:
            self._analyse(self._pending.pop(0))

    def _analyse(self, t_cross: int) -> None:
        t0, t1 = t_cross - self.half_window_ns, t_cross + self.half_window_ns
        te, th = self._enc.window(t0, t1)
        ti, wz = self._imu.window(t0, t1 + int(self.max_delay_s * NS))
        if te.size < 20 or ti.size < 100:
            return
        est = fit_reversal(
            (ti - t_cross) / NS, wz, (te - t_cross) / NS, th, max_delay_s=self.max_delay_s
        )
        if est is None or abs(est.gyro_z_scale - 1.0) > self.max_scale_error + 3.0 * est.gyro_z_scale_sigma:
            self.rejected += int(est is not None)
            return
        f = self.fused
        if f is not None and f.n_reversals >= 2:
            zd = abs(est.delay_s - f.delay_s) / np.hypot(est.delay_sigma_s, f.delay_sigma_s)
            zs = abs(est.gyro_z_scale - f.gyro_z_scale) / np.hypot(est.gyro_z_scale_sigma, f.gyro_z_scale_sigma)
            if zd > 5.0 or zs > 5.0:
                self.rejected += 1
                return
        self._estimates.append(est)
        self._estimates = self._estimates[-50:]
        wd = np.array([1.0 / e.delay_sigma_s**2 for e in self._estimates])
        ws = np.array([1.0 / e.gyro_z_scale_sigma**2 for e in self._estimates])
        d = float(np.sum(wd * [e.delay_s for e in self._estimates]) / wd.sum())
        sc = float(np.sum(ws * [e.gyro_z_scale for e in self._estimates]) / ws.sum())
        self.fused = TimingEstimate(
            delay_s=d,
            delay_sigma_s=float(1.0 / np.sqrt(wd.sum())),
            gyro_z_scale=sc,
            gyro_z_scale_sigma=float(1.0 / np.sqrt(ws.sum())),
            n_reversals=len(self._estimates),
            t_ns=int(t_cross),
        )
        self._new = True

    def poll(self) -> TimingEstimate | None:
        """The fused estimate if a reversal was analysed since the last poll, else None."""
        if self._new:
            self._new = False
            return self.fused
        return None


class DelayTracker:
    """The delay estimates as the live engine takes them (``live.estimate_imu_timing``).

    The calibrator (None when disabled) sees every raw sample; after each analysed reversal
    :meth:`poll` gives the fused estimate.  ``timing`` is the estimate in use; one that comes
    while the smoother runs waits in ``pending`` for the next keyframe.  An estimate replaces
    the delay in use only when it differs by more than 3 of its sigmas (and 50 us):
    :meth:`differs`.
    """

    def __init__(self, enabled: bool, max_scale_error: float) -> None:
        self._enabled = enabled
        self._max_scale_error = max_scale_error
        self.calibrator = ReversalCalibrator(max_scale_error=max_scale_error) if enabled else None
        self.timing: TimingEstimate | None = None
        self.pending: TimingEstimate | None = None

    def clear(self) -> None:
        """A fresh calibrator and nothing pending (an engine reset); ``timing`` is kept."""
        self.pending = None
        if self.calibrator is not None:
            self.calibrator = ReversalCalibrator(max_scale_error=self._max_scale_error)

    def add_imu(self, t_ns: int, gyro_z: float) -> None:
        if self.calibrator is not None:
            self.calibrator.add_imu(t_ns, gyro_z)

    def add_encoder(self, t_ns: int, angle: float) -> None:
        if self.calibrator is not None:
            self.calibrator.add_encoder(t_ns, angle)

    def poll(self) -> TimingEstimate | None:
        return self.calibrator.poll() if self.calibrator is not None else None

    def take_pending(self) -> TimingEstimate | None:
        est, self.pending = self.pending, None
        return est

    @staticmethod
    def differs(est: TimingEstimate, delay_s: float) -> bool:
        """Whether ``est`` should replace the delay in use, delay_s."""
        return abs(est.delay_s - delay_s) > max(3.0 * est.delay_sigma_s, 5e-5)
