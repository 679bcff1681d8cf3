"""Online IMU delay and gyro-z scale from the rotating head's reversals (encoder vs gyroscope).

The head turns about the base z axis; the encoder reports its angle theta(t) with correct
stamps, the gyroscope's z axis sees ``omega_z~(s) = A (theta_dot(s - delay) + omega_base_z(s - delay)) + b_z``
(``s`` the IMU stamp, ``A = 1 + S_z`` the scale factor; A also contains cos(tilt) of the
gyro z axis w.r.t. the rotation axis, which is the factor the live engine must undo for
rotations about that axis).  The base yaw rate is unknown but smooth, the head's rate
jumps by 2 x 150 deg/s in under a second at a reversal: in a window of a few seconds
around a reversal ``A``, ``delay`` and a quadratic polynomial (base yaw rate + bias) are
fitted, the delay by a grid search over the residual sum of squares refined by a
parabola, A and the polynomial by linear least squares at each candidate delay.

What a rotation pattern makes observable: reversals -> delay and A (and not the bias:
it is absorbed with the base rate); a constant rate without reversals -> neither (the
delay shifts nothing, the scale mixes with the bias); no rotation -> nothing.  So the
estimator only reports after a reversal and the engine keeps the configured prior
(``imu.delay_s``, no scale correction) until then.
"""
from __future__ import annotations

from dataclasses import dataclass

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


def fit_reversal(
    t_imu_s: np.ndarray,
    gyro_z: np.ndarray,
    t_enc_s: np.ndarray,
    theta: np.ndarray,
    *,
    max_delay_s: float = 0.02,
    step_s: float = 0.0005,
) -> TimingEstimate | None:
    """Fit delay and scale on one window around a reversal.

    t_imu_s (n,) IMU stamps and gyro_z (n,) rad/s; t_enc_s (k,) encoder stamps and theta
    (k,) UNWRAPPED angle (rad); all times in seconds relative to a common epoch.  Returns
    None when the window does not contain a usable reversal.
    """
    from scipy.interpolate import CubicSpline

    t_e = np.asarray(t_enc_s, dtype=float)
    th = np.asarray(theta, dtype=float)
    order = np.argsort(t_e)
    t_e, th = t_e[order], th[order]
    keep = np.concatenate([[True], np.diff(t_e) > 0])
    t_e, th = t_e[keep], th[keep]
    if t_e.size < 20:
        return None
    rate = CubicSpline(t_e, th).derivative()
    s = np.asarray(t_imu_s, dtype=float)
    w = np.asarray(gyro_z, dtype=float)
    inside = (s - max_delay_s > t_e[0] + 0.05) & (s + max_delay_s < t_e[-1] - 0.05)
    s, w = s[inside], w[inside]
    if s.size < 50:
        return None
    r0 = rate(s)
    if r0.max() < 0.5 or r0.min() > -0.5:  # no sign change of a real rotation: no reversal
        return None
    tau = s - s.mean()
    tau = tau / max(np.abs(tau).max(), 1e-9)
    delays = np.arange(-max_delay_s, max_delay_s + 0.5 * step_s, step_s)
    enc = rate(s[None, :] - delays[:, None])  # (d, n)
    X = np.empty((delays.size, s.size, 4))
    X[..., 0] = enc
    X[..., 1] = 1.0
    X[..., 2] = tau
    X[..., 3] = tau * tau
    XtX = np.einsum("dni,dnj->dij", X, X)
    Xty = np.einsum("dni,n->di", X, w)
    beta = np.linalg.solve(XtX, Xty[..., None])[..., 0]
    resid = w[None, :] - np.einsum("dni,di->dn", X, beta)
    rss = np.einsum("dn,dn->d", resid, resid)
    i = int(np.argmin(rss))
    if i == 0 or i == delays.size - 1:
        return None  # minimum on the border: delay outside the search range or no signal
    y0, y1, y2 = rss[i - 1], rss[i], rss[i + 1]
    curv = (y0 - 2.0 * y1 + y2) / step_s**2  # d2 RSS / d delay^2
    if curv <= 0:
        return None
    delay = delays[i] + 0.5 * step_s * (y0 - y2) / (y0 - 2.0 * y1 + y2)
    Xd = np.stack([rate(s - delay), np.ones_like(s), tau, tau * tau], axis=1)
    b, res, *_ = np.linalg.lstsq(Xd, w, rcond=None)
    dof = max(s.size - 5, 1)
    sigma2 = float(np.sum((w - Xd @ b) ** 2) / dof)
    cov = sigma2 * np.linalg.inv(Xd.T @ Xd)
    # floors: the formal sigmas ignore the base-rate model error (measured: ~3x too small)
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
    Estimates further than 5 sigma from the running fusion are rejected (``rejected``).
    Memory is bounded by ``buffer_s`` of data.
    """

    def __init__(
        self,
        *,
        imu_rate_hz: float = 400.0,
        half_window_s: float = 1.6,
        min_rate: float = 1.0,
        buffer_s: float = 6.0,
        max_delay_s: float = 0.02,
        max_scale_error: float = 0.003,
    ) -> None:
        self.half_window_ns = int(half_window_s * NS)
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
        if est is None or abs(est.gyro_z_scale - 1.0) > self.max_scale_error:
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
        self._estimates = self._estimates[-20:]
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
