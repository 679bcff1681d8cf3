"""IMU calibration from the scanner's rotating head used as a single-axis rotary table.

The head turns about its vertical axis at about +-150 deg/s and reverses every 15 s; the
encoder reports the head angle ``theta(t)`` relative to the base.  Comparing the gyroscope
with the encoder gives the IMU time delay ``delta`` (stamp minus physical sampling time,
MATH.md "IMU measurement model"), the gyro z scale factor ``S_z`` and bias ``b_z``, the
tilt of the rotation axis in the imu frame (the gyro x/y response to the head rate) and the
gyro x/y turn-on biases.  Model of the gyro (imu frame, rad/s) at stamp ``s``::

    omega~(s) = (I + S) ( a (sigma theta_dot(s - delta) + omega_ax(s - delta))
                          + R_z(sigma theta)^T omega_h(s - delta) ) + b + e

with ``a`` the unit rotation axis in imu axes (``a_z > 0``), ``sigma = +-1`` the encoder's
sense relative to imu z, ``omega_ax`` the base's own rate about the axis (Earth rate on a
static base, the vehicle's yaw rate on a moving one) and ``omega_h`` the base's horizontal
rate in base axes.  The encoder is the time reference: ``delta`` is relative to its clock.

Method.  The gyro is integrated exactly (trapezoid over the stamps) over short windows of
``window_s`` (default 20 ms), ``y_k = int_{s_a}^{s_b} omega~ ds``; the model integrates to
``A (theta(s_b - delta) - theta(s_a - delta)) + b L + ...`` where ``theta`` is a cubic
interpolant of the unwrapped encoder angles -- angles, not differentiated angles, so the
encoder noise is not amplified.  ``A = sigma (1 + S_z) a_z``.  ``delta`` enters non-linearly
and is found by a coarse scan followed by Gauss-Newton on all z parameters at once; the
x/y rows are then linear at the estimated delay.  Weights come from the residuals
(a-posteriori noise density), windows with residuals beyond 5 robust sigma are dropped
once, every parameter carries a weak prior so that an unobservable one stays finite and
is *reported* as unobservable instead of breaking the solve.  Reported sigmas are sandwich
(Newey-West) covariances from the residuals' own autocorrelation over ``hac_bandwidth_s``:
unmodelled base motion and encoder noise shared by neighbouring windows are accounted for.
Unobservable delay/scale/tilt are then pinned at their reference values (see
``reference_sigma``) and the rest re-estimated conditionally, with the pinned values'
uncertainty added ("consider" covariance).

Base motion ("auto" decides from the residuals of the static fit):

- ``static``: omega_ax is the known Earth rate ``W_e sin(lat)`` when ``latitude_deg`` is
  given (otherwise it ends up in b_z, at most 0.004 deg/s), omega_h a constant 2-vector.
- ``moving``: omega_ax and omega_h are cubic B-splines with knots every
  ``base_knot_spacing_s`` (default 1 s).  The head-rate reversals (300 deg/s within a
  fraction of a second) are far sharper than anything the base spline can follow, so
  delta and S_z stay observable from the reversal ramps; b_z is *not* (a constant gyro
  bias and a constant base yaw rate are the same signal) and is returned as NaN.

What each rotation pattern makes observable (the estimator detects all of this from the
covariance, the table is the reason):

=============================  =====  =====  =====  ==========  ==========
rotation pattern               delta  S_z    b_z    tilt x/y    b_x, b_y
=============================  =====  =====  =====  ==========  ==========
none                           --     --     --     --          --   (DataError)
constant rate, no reversal     --(1)  --(2)  --(2)  --(3)       --(3)
alternating, static base       yes    yes    yes    yes         yes
alternating, moving base       yes    yes    no     yes         yes
=============================  =====  =====  =====  ==========  ==========

(1) only from start/stop ramps if the recording contains them; (2) a constant rate makes
``A theta_dot`` and ``b`` the same constant: only ``A theta_dot + b`` is known; (3) likewise
the tilt response ``a_x theta_dot`` and b_x.  Warnings name the parameter, its strongest
correlation partner and the reason; ``observable`` flags each parameter.  A parameter is
flagged when its posterior sigma exceeds 30 % of its (weak) prior sigma or is more than
``max_inflation`` times its sigma with every other parameter known.

S_z is the scale along the imu z axis: ``1 + S_z = |A| / a_z`` with ``a_z`` from the
estimated tilt (an orthogonal gyro triad is assumed; S_x, S_y are not observable from a
rotation about z).  The tilt components are ``a_x, a_y`` in rad (small angles).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.interpolate import CubicSpline, PPoly

from kls_fusion.errors import ConfigError, DataError, EstimationError
from kls_fusion.estimation.spline.bspline import KnotGrid, basis_weights, fit_grid
from kls_fusion.geometry.earth import OMEGA_EARTH
from kls_fusion.types import FrameAngles, ImuSamples

BASE_MOTIONS = ("auto", "static", "moving")
Z_NAMES_STATIC = ("delay_s", "gyro_scale_z", "gyro_bias_z")
Z_NAMES_MOVING = ("delay_s", "gyro_scale_z")
XY_NAMES = ("axis_tilt_x", "gyro_bias_x", "axis_tilt_y", "gyro_bias_y")

# weak priors (1-sigma): large against what the data give, only there to keep the solve regular
_PRIOR_DELAY = 0.1  # s
_PRIOR_GAIN = 0.1  # on A, the signed gain (1 + S_z) a_z
_PRIOR_BIAS = 0.1  # rad/s
_PRIOR_TILT = 0.1  # rad
_PRIOR_BASE_RATE = 10.0  # rad/s, on base-rate spline control points / the constant base rate
_OBS_RATIO = 0.3  # posterior sigma / reference sigma above which a parameter is not observable
REFERENCE_SIGMA = {  # what is known without this calibration (the ImuConfig defaults)
    "delay_s": 0.01,  # s
    "gyro_scale_z": 1e-3,  # 1000 ppm
    "gyro_bias": 5e-3,  # rad/s
    "axis_tilt": 0.01,  # rad
}


@dataclass(frozen=True, eq=False)
class RotationCalibration:
    """Result of :func:`calibrate_rotation`; SI units (s, rad, rad/s), 1-sigma.

    delay_s: IMU stamp minus physical sampling time, relative to the encoder clock.
    gyro_scale_z: S_z (dimensionless, ppm = 1e6 S_z); gyro_bias: (3,) b in rad/s, NaN where
    not observable (b_z on a moving base); axis_imu: (3,) unit rotation axis in imu axes;
    axis_tilt / axis_tilt_sigma: (2,) its x, y components (rad).  base_rate_h (and _sigma):
    (2,) the constant horizontal base rate (rad/s) in the base axes of encoder angle zero
    (static base; NaN on a moving one): the Earth rate's horizontal part, W_e cos(lat) in
    magnitude, on a level static base.
    encoder_sign: +1 if the encoder angle grows with positive rotation about imu z.
    gyro_noise_density: (3,) white noise density from the residuals, rad/s/sqrt(Hz).
    correlation: (p, p) correlation of the parameters ``parameter_names`` (z block and x/y
    block are estimated one after the other, so the cross terms are zero).
    observable: name -> bool; warnings: separability problems; notes: information.
    """

    delay_s: float
    delay_sigma_s: float
    gyro_scale_z: float
    gyro_scale_z_sigma: float
    gyro_bias: np.ndarray
    gyro_bias_sigma: np.ndarray
    axis_imu: np.ndarray
    axis_tilt: np.ndarray
    axis_tilt_sigma: np.ndarray
    base_rate_h: np.ndarray
    base_rate_h_sigma: np.ndarray
    base_motion: str
    encoder_sign: int
    n_reversals: int
    duration_s: float
    n_windows: int
    n_rejected: int
    gyro_noise_density: np.ndarray
    parameter_names: tuple[str, ...]
    correlation: np.ndarray
    observable: dict[str, bool]
    warnings: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def gyro_scale_z_ppm(self) -> float:
        return 1e6 * self.gyro_scale_z

    def estimate(self, name: str) -> tuple[float, float]:
        """(value, sigma) of a parameter by name: delay_s (s), gyro_scale_z (1), gyro_bias_x/y/z
        (rad/s), axis_tilt_x/y (rad)."""
        table = {
            "delay_s": (self.delay_s, self.delay_sigma_s),
            "gyro_scale_z": (self.gyro_scale_z, self.gyro_scale_z_sigma),
            "gyro_bias_x": (self.gyro_bias[0], self.gyro_bias_sigma[0]),
            "gyro_bias_y": (self.gyro_bias[1], self.gyro_bias_sigma[1]),
            "gyro_bias_z": (self.gyro_bias[2], self.gyro_bias_sigma[2]),
            "axis_tilt_x": (self.axis_tilt[0], self.axis_tilt_sigma[0]),
            "axis_tilt_y": (self.axis_tilt[1], self.axis_tilt_sigma[1]),
        }
        if name not in table:
            raise KeyError(f"unknown calibration parameter {name!r}; known: {', '.join(table)}")
        v, s = table[name]
        return float(v), float(s)

    def summary_lines(self) -> list[str]:
        """Human-readable estimates with 1-sigma, one per line."""
        d = 180.0 / math.pi
        pinned = self.extra.get("pinned", ())

        def flag(name: str) -> str:
            if self.observable.get(name, False):
                return ""
            return "   (not observable, pinned to its prior)" if name in pinned else "   (not observable)"

        lines = [
            f"IMU delay             {1e3 * self.delay_s:+10.4f} ms    +- {1e3 * self.delay_sigma_s:.4f} ms"
            + flag("delay_s"),
            f"gyro z scale          {self.gyro_scale_z_ppm:+10.1f} ppm   +- {1e6 * self.gyro_scale_z_sigma:.1f} ppm"
            + flag("gyro_scale_z"),
        ]
        for i, ax in enumerate("xyz"):
            if np.isfinite(self.gyro_bias[i]):
                lines.append(f"gyro {ax} bias           {d * self.gyro_bias[i]:+10.5f} deg/s "
                             f"+- {d * self.gyro_bias_sigma[i]:.5f} deg/s" + flag(f"gyro_bias_{ax}"))
            else:
                lines.append(f"gyro {ax} bias           not observable ({self.base_motion} base)")
        for i, ax in enumerate("xy"):
            lines.append(f"rotation axis tilt {ax}  {1e3 * self.axis_tilt[i]:+10.4f} mrad  "
                         f"+- {1e3 * self.axis_tilt_sigma[i]:.4f} mrad" + flag(f"axis_tilt_{ax}"))
        lines.append(
            f"base {self.base_motion}, encoder sign {self.encoder_sign:+d}, {self.n_reversals} reversals, "
            f"{self.duration_s:.1f} s, {self.n_windows} windows ({self.n_rejected} rejected), "
            f"gyro noise {self.gyro_noise_density[2]:.3g} rad/s/sqrt(Hz)"
        )
        lines += [f"warning: {w}" for w in self.warnings]
        lines += [f"note: {n}" for n in self.notes]
        return lines

    def to_config_fragment(self, imu_cfg: Any = None) -> dict[str, Any]:
        """``{kls_fusion: {ros__parameters: {imu: {...}, extrinsics: {...}}}}`` with the observable
        estimates as priors, and the head geometry: the encoder's sense and, where observable, the imu's
        tilt against the rotation axis (``extrinsics.axis_tilt_deg`` x, y: the axis in imu axes is
        (-tilt_y, tilt_x, 1) to first order, :class:`kls_fusion.geometry.head.HeadModel`).

        Parameters that are not observable keep the values of ``imu_cfg`` (an ImuConfig;
        default: the package defaults), so loading the fragment over a config never
        replaces a prior by a number the data did not support.
        """
        if imu_cfg is None:
            from kls_fusion.config import ImuConfig

            imu_cfg = ImuConfig()
        ok = self.observable
        scale_prior = [float(v) for v in imu_cfg.gyro.scale_prior_ppm]
        scale_sigma = [float(v) for v in imu_cfg.gyro.scale_prior_sigma_ppm or [imu_cfg.gyro.scale_sigma_ppm] * 3]
        bias_prior = [float(v) for v in imu_cfg.gyro.bias_prior]
        bias_sigma = [float(v) for v in imu_cfg.gyro.bias_prior_sigma or [imu_cfg.gyro.turn_on_bias_sigma] * 3]
        imu: dict[str, Any] = {}
        if ok.get("delay_s", False):
            imu["delay_s"] = float(self.delay_s)
            imu["delay_sigma_s"] = float(self.delay_sigma_s)
        if ok.get("gyro_scale_z", False):
            scale_prior[2] = float(self.gyro_scale_z_ppm)
            scale_sigma[2] = float(1e6 * self.gyro_scale_z_sigma)
        for i, ax in enumerate("xyz"):
            if ok.get(f"gyro_bias_{ax}", False) and np.isfinite(self.gyro_bias[i]):
                bias_prior[i] = float(self.gyro_bias[i])
                bias_sigma[i] = float(self.gyro_bias_sigma[i])
        imu["gyro"] = {"scale_prior_ppm": scale_prior, "scale_prior_sigma_ppm": scale_sigma,
                       "bias_prior": bias_prior, "bias_prior_sigma": bias_sigma}
        params: dict[str, Any] = {"imu": imu, "extrinsics": {"encoder_sense": int(self.encoder_sign)}}
        if ok.get("axis_tilt_x", False) and ok.get("axis_tilt_y", False) and np.all(np.isfinite(self.axis_tilt)):
            a_x, a_y = (float(v) for v in self.axis_tilt)
            params["extrinsics"]["axis_tilt_deg"] = [float(np.degrees(a_y)), float(np.degrees(-a_x))]
        return {"kls_fusion": {"ros__parameters": params}}


# ----------------------------------------------------------------------------- preparation
@dataclass
class _Data:
    t_ref_ns: int
    y: np.ndarray  # (nw, 3) gyro integrals over the windows, rad
    s_a: np.ndarray  # (nw,) window start stamp, s relative to t_ref
    s_b: np.ndarray  # (nw,) window end stamp
    L: np.ndarray  # (nw,) s_b - s_a
    theta: PPoly  # unwrapped encoder angle (rad) vs physical time (s relative to t_ref)
    sign: int
    n_reversals: int
    rate_nominal: float  # rad/s, 95th percentile of the smoothed |theta_dot|
    duration_s: float
    smooth_half_s: float  # half width of the central difference used for the delay Jacobian
    delay_lo: float
    delay_hi: float


def _sort_unique(t_ns: np.ndarray) -> np.ndarray:
    order = np.argsort(t_ns, kind="stable")
    ts = t_ns[order]
    keep = np.ones(ts.shape[0], dtype=bool)
    keep[1:] = ts[1:] != ts[:-1]
    return order[keep]


def _encoder_interpolant(t: np.ndarray, theta: np.ndarray, bad: np.ndarray) -> PPoly:
    """Piecewise cubic interpolant, one not-a-knot spline per gap-free run; gaps are bridged
    linearly (windows inside gaps are rejected anyway) so a gap's ringing stays local."""
    breaks = np.flatnonzero(bad)  # interval j = (t[j], t[j+1]) is a gap
    starts = np.concatenate(([0], breaks + 1))
    ends = np.concatenate((breaks, [t.shape[0] - 1]))  # inclusive
    xs: list[np.ndarray] = []
    cs: list[np.ndarray] = []
    for a, b in zip(starts, ends):
        if b > a:
            seg = CubicSpline(t[a : b + 1], theta[a : b + 1], bc_type="not-a-knot")
            c = seg.c
            if c.shape[0] < 4:  # 2-point segments come back linear
                c = np.vstack([np.zeros((4 - c.shape[0], c.shape[1])), c])
            xs.append(seg.x[:-1])
            cs.append(c)
        if b < t.shape[0] - 1:  # the gap after this run: a straight line
            slope = (theta[b + 1] - theta[b]) / (t[b + 1] - t[b])
            xs.append(t[b : b + 1])
            cs.append(np.array([[0.0], [0.0], [slope], [theta[b]]]))
    x = np.concatenate(xs + [t[-1:]])
    return PPoly(np.hstack(cs), x, extrapolate=True)


def _prepare(
    imu: ImuSamples,
    frames: FrameAngles | None,
    *,
    window_s: float,
    delay0_s: float,
    max_delay_s: float,
    min_duration_s: float,
    min_rate: float,
    gyro_saturation: float,
    imu_topic: str,
    frame_topic: str,
) -> _Data:
    if frames is None or len(frames) == 0:
        raise DataError(
            f"no encoder angles: topic {frame_topic} is missing or empty; the rotation calibration "
            f"needs the head angle (sensor_msgs/msg/JointState)"
        )
    if len(frames) < 10:
        raise DataError(f"topic {frame_topic}: only {len(frames)} encoder angles")
    if len(imu) < 10:
        raise DataError(f"topic {imu_topic}: only {len(imu)} IMU samples")
    imu = imu.select(_sort_unique(imu.t_ns))
    frames = frames.select(_sort_unique(frames.t_ns))
    fin = np.all(np.isfinite(imu.gyro), axis=1)
    fin_e = np.isfinite(frames.angle)
    frames = frames.select(fin_e)
    t_ref_ns = int(max(imu.t_ns[0], frames.t_ns[0]))
    s = (imu.t_ns - t_ref_ns) * 1e-9
    te = (frames.t_ns - t_ref_ns) * 1e-9
    gyro = np.where(fin[:, None], imu.gyro, 0.0)
    ok = fin & (np.max(np.abs(gyro), axis=1) < gyro_saturation)

    overlap = min(s[-1], te[-1]) - max(s[0], te[0])
    if overlap < min_duration_s:
        raise DataError(
            f"recording too short for the rotation calibration: {max(overlap, 0.0):.1f} s of overlapping "
            f"data on {imu_topic} and {frame_topic}, need at least {min_duration_s:.1f} s"
        )

    # gyro integrals: trapezoid per stamp interval, cumulative
    h = np.diff(s)
    h_nom = float(np.median(h))
    inc = 0.5 * (gyro[1:] + gyro[:-1]) * h[:, None]
    G = np.vstack([np.zeros((1, 3)), np.cumsum(inc, axis=0)])
    bad_iv = (h > 1.5 * h_nom) | ~ok[1:] | ~ok[:-1]
    m = max(1, int(round(window_s / h_nom)))
    a = np.arange(0, s.shape[0] - m, m)
    b = a + m
    bad_cum = np.concatenate(([0], np.cumsum(bad_iv)))
    win_ok = (bad_cum[b] - bad_cum[a]) == 0

    # encoder: sense, gyro-aided unwrapping (robust to gaps longer than half a turn)
    he = np.diff(te)
    he_nom = float(np.median(he))
    bad_e = he > 3.5 * he_nom
    theta_raw = frames.angle.astype(float)
    plain = np.unwrap(theta_raw)
    tm = 0.5 * (te[1:] + te[:-1])
    rate_e = np.diff(plain) / he
    gz_mid = np.interp(tm, s, gyro[:, 2])
    use = ~bad_e
    corr = float(np.sum(rate_e[use] * gz_mid[use]))
    sign = 1 if corr >= 0.0 else -1
    Gz_e = np.interp(te, s, G[:, 2])
    pred = sign * np.diff(Gz_e)
    d_raw = np.diff(theta_raw)
    d = d_raw - 2.0 * np.pi * np.round((d_raw - pred) / (2.0 * np.pi))
    theta_u = theta_raw[0] + np.concatenate(([0.0], np.cumsum(d)))
    pp = _encoder_interpolant(te, theta_u, bad_e)

    # nominal head rate and reversals from a 0.2 s central difference
    grid = np.arange(te[0] + 0.1, te[-1] - 0.1, 0.05)
    if grid.size < 4:
        raise DataError(f"topic {frame_topic}: encoder angles span only {te[-1] - te[0]:.2f} s")
    r = (pp(grid + 0.1) - pp(grid - 0.1)) / 0.2
    in_gap = np.zeros(grid.shape, dtype=bool)
    if np.any(bad_e):
        gi = np.searchsorted(te, grid, side="right") - 1
        gi = np.clip(gi, 0, bad_e.shape[0] - 1)
        in_gap = bad_e[gi]
    r_ok = r[~in_gap]
    nominal = float(np.percentile(np.abs(r_ok), 95)) if r_ok.size else 0.0
    if nominal < min_rate:
        raise DataError(
            f"no head rotation on {frame_topic}: nominal rate {math.degrees(nominal):.3f} deg/s "
            f"(need {math.degrees(min_rate):.1f} deg/s); without rotation neither delay nor scale "
            f"is observable"
        )
    state = np.where(r_ok > 0.5 * nominal, 1, np.where(r_ok < -0.5 * nominal, -1, 0))
    state = state[state != 0]
    n_rev = int(np.count_nonzero(np.diff(state) != 0)) if state.size else 0

    # windows: the encoder must cover [s_a - delta, s_b - delta] for every delta in range,
    # plus the half width of the smoothing difference, without a gap
    w_half = max(0.025, 2.0 * he_nom)
    d_lo, d_hi = delay0_s - max_delay_s, delay0_s + max_delay_s
    lo = s[a] - d_hi - w_half
    hi = s[b] - d_lo + w_half
    inside = (lo >= te[0]) & (hi <= te[-1])
    ia = np.clip(np.searchsorted(te, lo, side="right") - 1, 0, te.shape[0] - 1)
    ib = np.clip(np.searchsorted(te, hi, side="left"), 0, te.shape[0] - 1)
    bad_e_cum = np.concatenate(([0], np.cumsum(bad_e)))
    no_gap = (bad_e_cum[ib] - bad_e_cum[ia]) == 0
    keep = win_ok & inside & no_gap
    if np.count_nonzero(keep) < 50:
        raise DataError(
            f"too few usable windows ({int(np.count_nonzero(keep))}) where {imu_topic} and {frame_topic} "
            f"overlap without gaps"
        )
    a, b = a[keep], b[keep]
    y = G[b] - G[a]
    return _Data(
        t_ref_ns=t_ref_ns,
        y=y,
        s_a=s[a],
        s_b=s[b],
        L=s[b] - s[a],
        theta=pp,
        sign=sign,
        n_reversals=n_rev,
        rate_nominal=nominal,
        duration_s=float(overlap),
        smooth_half_s=w_half,
        delay_lo=d_lo,
        delay_hi=d_hi,
    )


# ----------------------------------------------------------------------------- base splines
def _basis(grid: KnotGrid, t: np.ndarray, derivative: int = 0) -> sp.csr_array:
    """(n, m) sparse cubic B-spline basis (or its time derivative) at times t (s)."""
    i, u = grid.locate(t, margin_s=0.0)
    w = basis_weights(u, 4, derivative, grid.dt_s)
    n = t.shape[0]
    rows = np.repeat(np.arange(n), 4)
    cols = (i[:, None] + np.arange(4)[None, :]).ravel()
    return sp.csr_array((w.ravel(), (rows, cols)), shape=(n, grid.n_control(4)))


def _simpson(fa: Any, fm: Any, fb: Any, L: np.ndarray) -> Any:
    """Integral over windows of length L from values at start, middle and end (sparse or dense)."""
    Dl = sp.diags_array(L / 6.0)
    return Dl @ (fa + 4.0 * fm + fb)


def _base_grid(data: _Data, spacing: float) -> KnotGrid:
    t0 = float(data.s_a.min()) - data.delay_hi - 1e-6
    t1 = float(data.s_b.max()) - data.delay_lo + 1e-6
    return fit_grid(t0, t1, spacing)


# ----------------------------------------------------------------------------- z fit
@dataclass
class _Fit:
    x: np.ndarray  # (p,) all parameters, fixed ones at their pinned values
    names: tuple[str, ...]  # the first q parameters (calibration parameters)
    cov: np.ndarray  # (q, q) covariance; consider covariance when some are fixed
    H_diag: np.ndarray  # (q,) information diagonal (for the inflation test)
    fixed: np.ndarray  # (q,) bool, pinned (not estimated)
    noise: Any  # white noise density estimate(s), rad/s/sqrt(Hz)
    active: np.ndarray  # (nw,) bool, windows used
    residual: np.ndarray  # (nw,) or (nw, 2) residual rad (all windows)
    extra: dict[str, Any]


def _z_model(x: np.ndarray, data: _Data, *, moving: bool, earth_z: float, grid: KnotGrid | None
             ) -> tuple[np.ndarray, sp.csr_array]:
    """Model of the z gyro window integrals (nw,) rad and its Jacobian (nw, p).

    Static: x = [delta, A, b_z]; moving: x = [delta, A, c_0 .. c_{m-1}] (base-rate spline
    control points, rad/s, already multiplied by 1 + S_z).  The delay column uses the
    encoder rate smoothed by a central difference over +-smooth_half_s (0: unsmoothed), so
    that encoder noise does not masquerade as delay information where the rate is constant.
    """
    delta, A = x[0], x[1]
    pa, pb = data.s_a - delta, data.s_b - delta
    L = data.L
    th = data.theta
    Theta = th(pb) - th(pa)
    w = data.smooth_half_s
    if w > 0.0:
        rate_b = (th(pb + w) - th(pb - w)) / (2.0 * w)
        rate_a = (th(pa + w) - th(pa - w)) / (2.0 * w)
    else:  # the interpolant's own derivative (exact Jacobian of the model; noisier)
        rate_b, rate_a = th(pb, 1), th(pa, 1)
    reg = Theta + data.sign * earth_z * L
    f = A * reg
    d_delta = -A * (rate_b - rate_a)
    if moving:
        assert grid is not None
        c = x[2:]
        Ba, Bb = _basis(grid, pa), _basis(grid, pb)
        Bm = _basis(grid, 0.5 * (pa + pb))
        I = _simpson(Ba, Bm, Bb, L)
        f = f + I @ c
        d_delta = d_delta - (Bb - Ba) @ c
        J = sp.hstack([sp.csr_array(np.column_stack([d_delta, reg])), I], format="csr")
    else:
        f = f + x[2] * L
        J = sp.csr_array(np.column_stack([d_delta, reg, L]))
    return f, J


def _solve_normal(H: Any, g: np.ndarray) -> np.ndarray:
    try:
        if H.shape[0] <= 400:
            return np.linalg.solve(H.toarray() if sp.issparse(H) else H, g)
        out: np.ndarray = spla.spsolve(sp.csc_matrix(H), g)
        return out
    except Exception as exc:  # pragma: no cover - singular system despite the priors
        raise EstimationError(f"rotation calibration: normal equations cannot be solved: {exc}") from exc


@dataclass
class _Scores:
    """What the robust covariance needs: the data Jacobian J (rows, p), the row weights w and
    residuals r (rows,; 0 weight = unused row), the series of each row (z: one; x/y: two)
    with its time index within the series, and the Bartlett window in lags."""

    J: Any
    w: np.ndarray
    r: np.ndarray
    series: np.ndarray
    time_index: np.ndarray
    lags: int


def _long_run(a: list[np.ndarray], r: list[np.ndarray], used: list[np.ndarray], lags: int) -> np.ndarray:
    """sum_{u,v} sum_{k,k'} a_u,k a_v,k'^T gamma_uv(k' - k) with gamma the residual auto- and
    cross-covariances of the series (stationary, biased estimator, Bartlett taper), (q, q).

    a: per series (n_t, q) influence rows (0 where unused); r: per series residuals (n_t,).
    The autocovariance is estimated from all residuals, not from their products with the
    influence, so it stays precise when the influence is concentrated (a few reversals).
    """
    q = a[0].shape[1]
    S = np.zeros((q, q))
    for u in range(len(a)):
        for v in range(len(a)):
            n_both = max(int(np.count_nonzero(used[u] & used[v])), 1)
            for lag in range(0, min(lags, a[u].shape[0] - 1) + 1):
                if lag == 0:
                    gamma = float(r[u] @ r[v]) / n_both
                    S += gamma * (a[u].T @ a[v])
                    continue
                kappa = 1.0 - lag / (lags + 1.0)
                gamma = float(r[u][:-lag] @ r[v][lag:]) / n_both
                C = a[u][:-lag].T @ a[v][lag:]
                # (u at k, v at k + lag) and its mirror (v at k + lag, u at k): both gamma_uv(lag)
                S += kappa * gamma * (C + C.T)
    return S


def _covariance(H: sp.csr_array, q: int, free: np.ndarray, ref: np.ndarray, scores: _Scores
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Covariances (q, q) of the calibration parameters: (robust, model), and the information
    diagonal (q,).

    Model covariance: the inverse of the information ``H``, valid for white residuals.
    Robust (reported) covariance: the sandwich H^-1 (J^T W Omega W J) H^-1 with Omega the
    residuals' own auto/cross-covariance (Bartlett window of ``scores.lags``), so unmodelled
    base motion or encoder noise correlated across windows is accounted for.
    Both carry the *consider* term ``K R_F K^T`` of the pinned parameters (K = H_EE^-1 H_EF,
    R_F = diag(ref_F^2)), so an estimate that is conditional on a pinned value carries that
    value's uncertainty; pinned parameters get variance ref^2.
    """
    E = np.flatnonzero(free)
    F = np.flatnonzero(~free)
    cal_E = [i for i in range(q) if free[i]]
    Hc = sp.csc_matrix(H)
    H_EE = Hc[E][:, E]
    pos = np.full(H.shape[0], -1)
    pos[E] = np.arange(E.shape[0])
    rhs = np.zeros((E.shape[0], len(cal_E) + F.shape[0]))
    rhs[pos[cal_E], np.arange(len(cal_E))] = 1.0
    if F.shape[0]:
        rhs[:, len(cal_E):] = Hc[E][:, F].toarray()
    if E.shape[0] <= 400:
        X = np.linalg.solve(H_EE.toarray(), rhs)
    else:
        X = spla.splu(sp.csc_matrix(H_EE)).solve(rhs)
    rows = pos[cal_E]
    X1 = X[:, : len(cal_E)]
    model = np.zeros((q, q))
    ce = np.ix_(cal_E, cal_E)
    model[ce] = X1[rows]
    robust = np.zeros((q, q))
    if cal_E:
        # influence of every row on the free calibration parameters, per series
        infl_rows = np.asarray(sp.csr_array(scores.J)[:, E] @ X1) * scores.w[:, None]
        n_t = int(scores.time_index.max()) + 1
        a, r, used = [], [], []
        for u in range(int(scores.series.max()) + 1):
            sel = scores.series == u
            au = np.zeros((n_t, len(cal_E)))
            ru = np.zeros(n_t)
            uu = np.zeros(n_t, dtype=bool)
            idx = scores.time_index[sel]
            ok = scores.w[sel] > 0
            au[idx] = infl_rows[sel]
            ru[idx] = np.where(ok, scores.r[sel], 0.0)
            uu[idx] = ok
            a.append(au)
            r.append(ru)
            used.append(uu)
        n_used = int(np.count_nonzero(scores.w))
        dof = n_used / max(n_used - E.shape[0], 1)
        robust[ce] = _long_run(a, r, used, scores.lags) * dof
    if F.shape[0]:
        K = X[rows, len(cal_E):]
        RF = np.diag(ref[F] ** 2)
        cal_idx = np.asarray(cal_E, dtype=np.int64)
        for cov in (model, robust):
            cov[ce] += K @ RF @ K.T
            cov[np.ix_(cal_idx, F)] = -K @ RF
            cov[np.ix_(F, cal_idx)] = (-K @ RF).T
            cov[np.ix_(F, F)] = RF
    return robust, model, H.diagonal()[:q]


def _robust_sigma(v: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


def _coarse_delay(data: _Data, earth_z: float, n: int = 41) -> float:
    """Best delay on a grid over the allowed range from the static z model (A, b only)."""
    best, best_cost = 0.5 * (data.delay_lo + data.delay_hi), np.inf
    X = np.empty((data.L.shape[0], 2))
    X[:, 1] = data.L
    yz = data.y[:, 2]
    for d in np.linspace(data.delay_lo, data.delay_hi, n):
        X[:, 0] = data.theta(data.s_b - d) - data.theta(data.s_a - d) + data.sign * earth_z * data.L
        coef, *_ = np.linalg.lstsq(X, yz, rcond=None)
        cost = float(np.sum((yz - X @ coef) ** 2))
        if cost < best_cost:
            best, best_cost = float(d), cost
    return best


def _fit_z(data: _Data, *, moving: bool, earth_z: float, delay_init: float, gain_init: float,
           knot_spacing: float, noise0: float, ref: np.ndarray, fixed: dict[int, float] | None = None,
           hac_lags: int = 100, max_iterations: int = 30) -> _Fit:
    """Gauss-Newton on the z rows.  ``fixed``: calibration parameter index -> pinned value."""
    grid = _base_grid(data, knot_spacing) if moving else None
    nb = grid.n_control(4) if grid is not None else 0
    p = 2 + (nb if moving else 1)
    q = 2 if moving else 3
    x = np.zeros(p)
    x[0], x[1] = delay_init, gain_init
    xp = np.zeros(p)
    xp[0], xp[1] = delay_init, float(data.sign)
    ps = np.full(p, _PRIOR_BASE_RATE if moving else _PRIOR_BIAS)
    ps[0], ps[1] = _PRIOR_DELAY, _PRIOR_GAIN
    free = np.ones(p, dtype=bool)
    for i, v in (fixed or {}).items():
        x[i], free[i] = v, False
    fi = np.flatnonzero(free)
    Pf = sp.diags_array(1.0 / ps[fi] ** 2)
    y = data.y[:, 2]
    L = data.L
    active = np.ones(L.shape[0], dtype=bool)
    noise = noise0

    def prior_cost(x: np.ndarray) -> float:
        return float(np.sum(((x[fi] - xp[fi]) / ps[fi]) ** 2))

    def solve(x: np.ndarray, active: np.ndarray, noise: float) -> tuple[np.ndarray, float]:
        for _ in range(max_iterations):
            f, J = _z_model(x, data, moving=moving, earth_z=earth_z, grid=grid)
            Jf = J[:, fi]
            r = np.where(active, y - f, 0.0)
            wgt = np.where(active, 1.0 / (noise**2 * L), 0.0)
            H = sp.csr_array(Jf.T @ (sp.diags_array(wgt) @ Jf)) + Pf
            g = Jf.T @ (wgt * r) - (x[fi] - xp[fi]) / ps[fi] ** 2
            dx = _solve_normal(H, g)
            cost0 = float(np.sum(wgt * r**2)) + prior_cost(x)
            step, accepted = 1.0, False
            for _ in range(8):
                xn = x.copy()
                xn[fi] += step * dx
                xn[0] = float(np.clip(xn[0], data.delay_lo, data.delay_hi))
                fn, _ = _z_model(xn, data, moving=moving, earth_z=earth_z, grid=grid)
                rn = np.where(active, y - fn, 0.0)
                cost = float(np.sum(wgt * rn**2)) + prior_cost(xn)
                if cost <= cost0:
                    accepted = True
                    break
                step *= 0.5
            if not accepted:  # no decrease along the (approximate) Gauss-Newton step: converged
                break
            moved = abs(xn[0] - x[0])
            x = xn
            dof = max(int(np.count_nonzero(active)) - fi.shape[0], 1)
            noise = float(np.sqrt(np.sum(rn[active] ** 2 / L[active]) / dof))
            if moved < 1e-9 or cost0 - cost <= 1e-10 * cost0:
                break
        return x, noise

    x, noise = solve(x, active, noise)
    # one round of outlier rejection at 5 robust sigma (in units of the window noise)
    f, _ = _z_model(x, data, moving=moving, earth_z=earth_z, grid=grid)
    z = (y - f) / np.sqrt(L)
    active = np.abs(z - np.median(z)) <= 5.0 * max(_robust_sigma(z), 1e-300)
    if np.count_nonzero(~active):
        x, noise = solve(x, active, noise)
    f, J = _z_model(x, data, moving=moving, earth_z=earth_z, grid=grid)
    wgt = np.where(active, 1.0 / (noise**2 * L), 0.0)
    H = sp.csr_array(J.T @ (sp.diags_array(wgt) @ J)) + sp.diags_array(1.0 / ps**2)
    r = np.where(active, y - f, 0.0)
    nw = L.shape[0]
    scores = _Scores(J, wgt, r, np.zeros(nw, dtype=np.int64), np.arange(nw), hac_lags)
    cov, cov_model, Hd = _covariance(H, q, free, np.asarray(ref, dtype=float), scores)
    names = Z_NAMES_MOVING if moving else Z_NAMES_STATIC
    extra: dict[str, Any] = {"grid": grid, "cov_model": cov_model}
    return _Fit(x, names, cov, Hd, ~free[:q], noise, active, y - f, extra)


def _low_frequency_test(data: _Data, fit: _Fit, block_s: float = 1.0) -> tuple[float, float]:
    """RMS of 1-s block means of the static-model rate residual (rad/s) and its ratio to the
    white-noise expectation (estimated from differences of neighbouring windows)."""
    act = fit.active
    r = fit.residual[act]
    L = data.L[act]
    zr = r / np.sqrt(L)
    white = float(np.sqrt(0.5 * np.mean(np.diff(zr) ** 2)))  # noise density, insensitive to slow drifts
    blk = np.floor((data.s_a[act] - data.s_a[act][0]) / block_s).astype(np.int64)
    sum_r = np.bincount(blk, weights=r)
    sum_L = np.bincount(blk, weights=L)
    use = sum_L > 0.5 * block_s
    mean_rate = sum_r[use] / sum_L[use]
    expected = white / np.sqrt(sum_L[use])
    rms = float(np.sqrt(np.mean(mean_rate**2)))
    ratio = float(np.sqrt(np.mean((mean_rate / expected) ** 2)))
    return rms, ratio


# ----------------------------------------------------------------------------- x/y fit
def _fit_xy(data: _Data, zfit: _Fit, *, moving: bool, earth_z: float, noise0: float, ref: np.ndarray,
            fixed: dict[int, float] | None = None, hac_lags: int = 100) -> _Fit:
    """Linear fit of the x, y window integrals at the estimated delay.

    x = [m_x, b_x, m_y, b_y, (base horizontal rate: 2 constants | 2 splines)]; m is the
    x/y response to the rate about the rotation axis (= the axis tilt a_x, a_y).  The delay
    uncertainty is not propagated (the x/y rows barely depend on it).
    """
    delta, A = float(zfit.x[0]), float(zfit.x[1])
    pa, pb = data.s_a - delta, data.s_b - delta
    pm = 0.5 * (pa + pb)
    L = data.L
    sg = data.sign
    Theta = data.theta(pb) - data.theta(pa)
    if moving:
        grid = zfit.extra["grid"]
        Bs = [_basis(grid, t) for t in (pa, pm, pb)]
        base_ax = (_simpson(Bs[0], Bs[1], Bs[2], L) @ zfit.x[2:]) / abs(A)
    else:
        base_ax = earth_z * L
    Psi = sg * Theta + base_ax  # rotation about the axis, imu-z sense, rad
    phi = [sg * data.theta(t) for t in (pa, pm, pb)]
    n = L.shape[0]
    Z = np.zeros(n)
    cal_x = np.column_stack([Psi, L, Z, Z])
    cal_y = np.column_stack([Z, Z, Psi, L])
    if moving:
        c = [sp.diags_array(np.cos(v)) @ B for v, B in zip(phi, Bs)]
        Ic = _simpson(c[0], c[1], c[2], L)
        s = [sp.diags_array(np.sin(v)) @ B for v, B in zip(phi, Bs)]
        Is = _simpson(s[0], s[1], s[2], L)
        base_x = sp.hstack([Ic, Is])
        base_y = sp.hstack([-Is, Ic])
    else:
        cos_i = _simpson(np.cos(phi[0]), np.cos(phi[1]), np.cos(phi[2]), L)
        sin_i = _simpson(np.sin(phi[0]), np.sin(phi[1]), np.sin(phi[2]), L)
        base_x = sp.csr_array(np.column_stack([cos_i, sin_i]))
        base_y = sp.csr_array(np.column_stack([-sin_i, cos_i]))
    J = sp.vstack([sp.hstack([sp.csr_array(cal_x), base_x]), sp.hstack([sp.csr_array(cal_y), base_y])],
                  format="csr")
    yv = np.concatenate([data.y[:, 0], data.y[:, 1]])
    LL = np.concatenate([L, L])
    p = J.shape[1]
    ps = np.full(p, _PRIOR_BASE_RATE)
    ps[:4] = [_PRIOR_TILT, _PRIOR_BIAS, _PRIOR_TILT, _PRIOR_BIAS]
    xfix = np.zeros(p)
    free = np.ones(p, dtype=bool)
    for i, v in (fixed or {}).items():
        xfix[i], free[i] = v, False
    fi = np.flatnonzero(free)
    Jf = J[:, fi]
    y_f = yv - J @ xfix
    Pf = sp.diags_array(1.0 / ps[fi] ** 2)
    active = np.concatenate([zfit.active, zfit.active])
    noise = np.array([noise0, noise0])
    axis_of_row = np.concatenate([np.zeros(n, dtype=int), np.ones(n, dtype=int)])

    def solve(active: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        wgt = np.where(active, 1.0 / (noise[axis_of_row] ** 2 * LL), 0.0)
        H = sp.csr_array(Jf.T @ (sp.diags_array(wgt) @ Jf)) + Pf
        x = xfix.copy()
        x[fi] = _solve_normal(H, Jf.T @ (wgt * y_f))
        return x, yv - J @ x, wgt

    def update_noise(r: np.ndarray, active: np.ndarray) -> np.ndarray:
        out = np.empty(2)
        for k in range(2):
            sel = active & (axis_of_row == k)
            out[k] = float(np.sqrt(np.sum(r[sel] ** 2 / LL[sel]) / max(np.count_nonzero(sel) - fi.shape[0] / 2, 1)))
        return out

    for _ in range(2):  # residual-based noise per axis
        x, r, _ = solve(active, noise)
        noise = update_noise(r, active)
    zr = r / np.sqrt(LL)
    new_active = active.copy()
    for k in range(2):
        sel = axis_of_row == k
        zk = zr[sel]
        new_active[sel] &= np.abs(zk - np.median(zk)) <= 5.0 * max(_robust_sigma(zk), 1e-300)
    if np.count_nonzero(new_active != active):
        active = new_active
        x, r, _ = solve(active, noise)
        noise = update_noise(r, active)
    x, r, wgt = solve(active, noise)
    H = sp.csr_array(J.T @ (sp.diags_array(wgt) @ J)) + sp.diags_array(1.0 / ps**2)
    scores = _Scores(J, wgt, r, axis_of_row, np.concatenate([np.arange(n), np.arange(n)]), hac_lags)
    cov, cov_model, Hd = _covariance(H, 4, free, np.asarray(ref, dtype=float), scores)
    extra: dict[str, Any] = {"cov_model": cov_model}
    if not moving:
        extra["base_rate_h"] = x[4:6]
        full = _covariance(H, 6, free, np.concatenate([ref, [1.0, 1.0]]), scores)[0]
        extra["base_rate_h_sigma"] = np.sqrt(np.diag(full)[4:6])
    return _Fit(x, XY_NAMES, cov, Hd, ~free[:4], noise, active, r.reshape(2, n).T, extra)


# ----------------------------------------------------------------------------- observability
def _assess(fit: _Fit, ref: np.ndarray, *, max_inflation: float, moving: bool
            ) -> tuple[dict[str, bool], list[str]]:
    """Observability flags and warnings of a fit's calibration block.
    ``ref``: (q,) reference sigma of each parameter (what is known without this calibration)."""
    sig = np.sqrt(np.diag(fit.cov))  # robust: compared with the reference
    cov_m = fit.extra["cov_model"]
    sig_m = np.sqrt(np.diag(cov_m))  # model: structure (inflation, correlation partner)
    corr = cov_m / np.outer(sig_m, sig_m)
    observable: dict[str, bool] = {}
    warnings: list[str] = []
    q = len(fit.names)
    for i, name in enumerate(fit.names):
        ratio = sig[i] / ref[i]
        inflation = sig_m[i] * math.sqrt(fit.H_diag[i])
        ok = ratio <= _OBS_RATIO and inflation <= max_inflation
        observable[name] = bool(ok)
        if ok:
            continue
        others = [j for j in range(q) if j != i]
        j = max(others, key=lambda k: abs(corr[i, k])) if others else None
        if j is not None and abs(corr[i, j]) > 0.9:
            why = f"{name} is not separable from {fit.names[j]} (correlation {corr[i, j]:+.4f})"
        elif moving and inflation > max_inflation:
            why = f"{name} is not separable from the base's own rate (sigma inflated {inflation:.0f}x)"
        else:
            why = f"{name} is not observable: sigma {sig[i]:.3g} from the data, reference {ref[i]:.3g}"
        warnings.append(why)
    return observable, warnings


def _correlation(cov: np.ndarray) -> np.ndarray:
    sig = np.sqrt(np.diag(cov))
    out: np.ndarray = cov / np.outer(sig, sig)
    return out


# ----------------------------------------------------------------------------- public API
@dataclass(frozen=True)
class RotationCalibrationOptions:
    """Settings of :func:`calibrate_rotation` (defaults in brackets).

    base_motion: "static", "moving" or "auto" ["auto"]: static fit first; the base counts as moving
        when 1-s block means of its residual exceed ``moving_rate_threshold`` and twice the
        white-noise expectation.
    delay0_s, max_delay_s: the delay is searched in ``delay0_s +- max_delay_s`` [0 s, 0.05 s];
        ``delay0_s`` is also the value an unobservable delay is pinned to.
    window_s: gyro integration window [0.02 s]; longer than 2 sigma_theta^2 / N^2 so that encoder
        noise stays below gyro noise.
    base_knot_spacing_s: knot spacing of the base-rate splines on a moving base [1 s].
    min_duration_s, min_rate: DataError below these [10 s, 0.1 rad/s nominal head rate].
    gyro_saturation: samples with |omega| >= this on any axis are left out [inf rad/s].
    gyro_noise_density: starting value only; the weights come from the residuals [1e-4 rad/s/sqrt(Hz)].
    max_inflation: a parameter whose sigma exceeds this multiple of its sigma with all others known
        counts as not separable [10].
    moving_rate_threshold: RMS of the static fit's 1-s residual means above which the base counts as
        moving ("auto") [2e-4 rad/s].
    reference_sigma: what is known without this calibration (keys of REFERENCE_SIGMA, in their units;
        the command passes the config's priors) [REFERENCE_SIGMA].  A parameter is observable when its
        sigma is below 30 % of this; unobservable ones are pinned to a prior of this sigma (delay at
        ``delay0_s``, scale 0, biases 0, tilt 0) and re-solved, and flagged.
    hac_bandwidth_s: correlation time span over which residual autocorrelation enters the reported
        (sandwich, Newey-West) covariance [4 s].
    imu_topic, frame_topic: named in errors and warnings ["/imu/data", "/scanner/frame_angle"].
    """

    base_motion: str = "auto"
    delay0_s: float = 0.0
    max_delay_s: float = 0.05
    window_s: float = 0.02
    base_knot_spacing_s: float = 1.0
    min_duration_s: float = 10.0
    min_rate: float = 0.1
    gyro_saturation: float = math.inf
    gyro_noise_density: float = 1e-4
    max_inflation: float = 10.0
    moving_rate_threshold: float = 2e-4
    reference_sigma: Mapping[str, float] = field(default_factory=dict)
    hac_bandwidth_s: float = 4.0
    imu_topic: str = "/imu/data"
    frame_topic: str = "/scanner/frame_angle"

    def __post_init__(self) -> None:
        if self.base_motion not in BASE_MOTIONS:
            raise ConfigError(f"base_motion must be one of {BASE_MOTIONS}, got {self.base_motion!r}")
        unknown = sorted(set(self.reference_sigma) - set(REFERENCE_SIGMA))
        if unknown:
            raise ConfigError(f"reference_sigma: unknown keys {unknown} (known: {sorted(REFERENCE_SIGMA)})")


def calibrate_rotation(
    imu: ImuSamples,
    frames: FrameAngles | None,
    options: RotationCalibrationOptions | None = None,
    *,
    latitude_deg: float | None = None,
) -> RotationCalibration:
    """Estimate IMU delay, gyro z scale/bias, axis tilt and x/y biases from the head rotation.

    Args:
        imu: gyro samples (rad/s, imu frame) with stamps; unsorted/duplicated stamps are fixed.
        frames: encoder angles (rad, may wrap at +-pi or at 2 pi) with stamps; None or empty
            raises DataError naming ``options.frame_topic``.
        options: the settings (:class:`RotationCalibrationOptions`; None: the defaults).
        latitude_deg: removes the Earth rate about the (vertical) axis on a static base.

    Returns:
        :class:`RotationCalibration`.
    """
    opt = RotationCalibrationOptions() if options is None else options
    base_motion, delay0_s, window_s, frame_topic = opt.base_motion, opt.delay0_s, opt.window_s, opt.frame_topic
    refs = {**REFERENCE_SIGMA, **opt.reference_sigma}
    data = _prepare(
        imu, frames, window_s=window_s, delay0_s=delay0_s, max_delay_s=opt.max_delay_s,
        min_duration_s=opt.min_duration_s, min_rate=opt.min_rate, gyro_saturation=opt.gyro_saturation,
        imu_topic=opt.imu_topic, frame_topic=frame_topic,
    )
    notes: list[str] = []
    earth_z = 0.0
    if latitude_deg is not None:
        earth_z = OMEGA_EARTH * math.sin(math.radians(latitude_deg))

    d0 = _coarse_delay(data, earth_z)
    moving = base_motion == "moving"
    ref_all = np.array([refs["delay_s"], refs["gyro_scale_z"], refs["gyro_bias"]])
    lags = max(1, int(round(opt.hac_bandwidth_s / window_s)))
    zkw: dict[str, Any] = dict(knot_spacing=opt.base_knot_spacing_s, hac_lags=lags)
    zfit = _fit_z(data, moving=moving, earth_z=0.0 if moving else earth_z, delay_init=d0,
                  gain_init=float(data.sign), noise0=opt.gyro_noise_density, ref=ref_all[: 2 if moving else 3], **zkw)
    if base_motion == "auto":
        rms, ratio = _low_frequency_test(data, zfit)
        if rms > opt.moving_rate_threshold and ratio > 2.0:
            moving = True
            notes.append(
                f"base motion detected (1-s residual means {math.degrees(rms):.4f} deg/s RMS, "
                f"{ratio:.1f}x white noise): base rates estimated as splines"
            )
            zfit = _fit_z(data, moving=True, earth_z=0.0, delay_init=float(zfit.x[0]), gain_init=float(zfit.x[1]),
                          noise0=float(zfit.noise), ref=ref_all[:2], **zkw)
        else:
            notes.append(
                f"base static (1-s residual means {math.degrees(rms):.5f} deg/s RMS, {ratio:.1f}x white noise)"
            )
    if not moving and latitude_deg is None:
        notes.append("no latitude given: the Earth rate about the axis (<= 0.0042 deg/s) is part of gyro_bias_z")
    ez = 0.0 if moving else earth_z
    ref_z = ref_all[: len(zfit.names)]

    assess: dict[str, Any] = dict(max_inflation=opt.max_inflation, moving=moving)
    obs_z, warn_z = _assess(zfit, ref_z, **assess)
    # Pin the delay and the scale where the data cannot determine them (the bias stays free and
    # becomes conditional on the pinned values, its covariance carrying their reference
    # uncertainty): a free parameter on a ridge slides far away (errors in the encoder angle
    # pull A towards 0 when Theta is proportional to L) and drags the others with it.
    pinned_values = {0: float(delay0_s), 1: float(data.sign)}
    fix_z = {i: v for i, v in pinned_values.items() if not obs_z[zfit.names[i]]}
    if fix_z:
        zfit = _fit_z(data, moving=moving, earth_z=ez, delay_init=fix_z.get(0, float(zfit.x[0])),
                      gain_init=fix_z.get(1, float(zfit.x[1])), noise0=float(zfit.noise), ref=ref_z,
                      fixed=fix_z, **zkw)
    xykw: dict[str, Any] = dict(moving=moving, earth_z=ez, noise0=float(zfit.noise), hac_lags=lags)
    ref_xy = np.array([refs["axis_tilt"], refs["gyro_bias"], refs["axis_tilt"], refs["gyro_bias"]])
    xyfit = _fit_xy(data, zfit, ref=ref_xy, **xykw)
    obs_xy, warn_xy = _assess(xyfit, ref_xy, **assess)
    fix_xy = {i: 0.0 for i in (0, 2) if not obs_xy[XY_NAMES[i]]}
    if fix_xy:
        xyfit = _fit_xy(data, zfit, ref=ref_xy, fixed=fix_xy, **xykw)
    corr_z, corr_xy = _correlation(zfit.cov), _correlation(xyfit.cov)
    warnings = warn_z + warn_xy
    if data.n_reversals == 0:
        warnings.insert(0, (
            f"the head rotation on {frame_topic} never reverses (constant rate): gyro scale and bias, and "
            f"axis tilt and x/y bias, cannot be separated; the delay is observable only from rate changes"
        ))
    pinned = [n for n, f in zip(zfit.names + XY_NAMES, np.concatenate([zfit.fixed, xyfit.fixed])) if f]
    if pinned:
        notes.append(
            f"pinned to their reference priors (not estimated): {', '.join(pinned)}; the other estimates "
            f"are conditional on them and their sigmas include the reference uncertainty"
        )
    if moving:
        warnings.append(
            "gyro_bias_z is not observable on a moving base: a constant bias and a constant base yaw "
            "rate are the same signal (calibrate on a static base for b_z)"
        )
        obs_z["gyro_bias_z"] = False
        if not (obs_z["delay_s"] and obs_z["gyro_scale_z"]):
            warnings.append(
                "the base's own motion hides the reversal ramps: record about 2 min with the platform "
                "standing still while the head rotates (static base: every parameter is observable)"
            )
    if data.sign < 0:
        warnings.append(
            f"the encoder angle on {frame_topic} grows with negative rotation about imu z: check the "
            f"sign convention (R_base_imu = Rz(angle + offset) expects the opposite)"
        )

    # assemble
    sz = np.sqrt(np.diag(zfit.cov))
    sxy = np.sqrt(np.diag(xyfit.cov))
    A, sA = float(zfit.x[1]), float(sz[1])
    tilt = np.array([xyfit.x[0], xyfit.x[2]], dtype=float)
    tilt_sigma = np.array([sxy[0], sxy[2]])
    a_z = math.sqrt(max(1.0 - float(tilt @ tilt), 0.0))
    axis = np.array([tilt[0], tilt[1], a_z])
    scale = abs(A) / a_z - 1.0
    scale_sigma = sA / a_z
    bias = np.array([xyfit.x[1], xyfit.x[3], np.nan if moving else zfit.x[2]])
    bias_sigma = np.array([sxy[1], sxy[3], np.nan if moving else sz[2]])
    names = tuple(zfit.names) + XY_NAMES
    q1, q2 = len(zfit.names), len(XY_NAMES)
    corr = np.zeros((q1 + q2, q1 + q2))
    corr[:q1, :q1] = corr_z
    corr[q1:, q1:] = corr_xy
    noise = np.array([xyfit.noise[0], xyfit.noise[1], zfit.noise])
    base_h = xyfit.extra.get("base_rate_h", np.full(2, np.nan))
    active = zfit.active
    observable = {**obs_z, **obs_xy}
    return RotationCalibration(
        delay_s=float(zfit.x[0]),
        delay_sigma_s=float(sz[0]),
        gyro_scale_z=float(scale),
        gyro_scale_z_sigma=float(scale_sigma),
        gyro_bias=bias,
        gyro_bias_sigma=bias_sigma,
        axis_imu=axis,
        axis_tilt=tilt,
        axis_tilt_sigma=tilt_sigma,
        base_rate_h=np.asarray(base_h, dtype=float),
        base_rate_h_sigma=np.asarray(xyfit.extra.get("base_rate_h_sigma", np.full(2, np.nan)), dtype=float),
        base_motion="moving" if moving else "static",
        encoder_sign=data.sign,
        n_reversals=data.n_reversals,
        duration_s=data.duration_s,
        n_windows=int(active.shape[0]),
        n_rejected=int(np.count_nonzero(~active)),
        gyro_noise_density=noise,
        parameter_names=names,
        correlation=corr,
        observable=observable,
        warnings=tuple(warnings),
        notes=tuple(notes),
        extra={
            "t_ref_ns": data.t_ref_ns,
            "head_rate_nominal": data.rate_nominal,
            "gain_A": A,
            "pinned": tuple(pinned),
            "model_covariance_z": zfit.extra["cov_model"],  # white-residual covariance, for comparison
            "model_covariance_xy": xyfit.extra["cov_model"],
        },
    )
