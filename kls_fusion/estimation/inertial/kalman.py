"""Loosely coupled GNSS/INS error-state Kalman filter with a Rauch-Tung-Striebel smoother.

Step 1 of the workflow ("kalman"): an initial trajectory (pose of ``imu`` in ``map``), IMU
biases and the GNSS lever arm, from IMU and GNSS alone, with an automatic initial alignment.

Nominal state: ``R`` = R_map_imu, ``v``, ``p`` (map ENU), gyro/accel biases ``b_g, b_a``
(imu axes), optionally diagonal scale factors ``s_g, s_a`` and the lever arm ``l_g`` (imu axes).
It is integrated at IMU rate by :mod:`kls_fusion.estimation.inertial.strapdown` with the IMU model
``m = (I + S) x + b`` inverted (MATH.md eq. 2.4).

Error state (this order; ``StateLayout``), true = nominal "+" error::

    dp (3)  p = p^ + dp                 dv (3)  v = v^ + dv
    dth (3) R = Exp(dth) R^             LEFT / world-frame attitude error, map axes:
                                        dth_z is the heading error, dth_x, dth_y the tilt
    dbg (3), dba (3)  b = b^ + db       random walks (imu.*_bias_random_walk, see below)
    dsg (3), dsa (3)  s = s^ + ds       constants, only with imu.estimate_scale
    dlg (3)           l = l^ + dl       constant, only with extrinsics.estimate_l_gnss

Continuous error dynamics (linearized, D = diag(1/(1 + s^)))::

    dp_dot  = dv
    dv_dot  = G dp - 2 [w_ie]x dv - [R^ f^]x dth - R^ D (dba + diag(f^) dsa) - R^ n_a
    dth_dot = -[w_ie]x dth - R^ D (dbg + diag(w^) dsg) - R^ n_g

(G: gravity gradient).  With world-frame attitude errors, isotropic white noise n_a, n_g
maps to isotropic noise in map axes, so the discrete noise is the same every step.  The
transition over one IMU step is ``I + F dt + (F dt)^2 / 2`` in its significant blocks, with
trapezoidal averages of R^, R^ f^ over the step; the covariance is propagated at IMU rate.

Process noise: white noise densities imu.{gyro,accel}_noise_density; bias random walk
PSD ``K^2 + B^2 / 100 s`` (K = imu.*_bias_random_walk, B = imu.*_bias_instability: the bias
instability is admitted as a random walk that reaches B in 100 s; ``bias_model.bias_process_density``,
the batch's too).

GNSS update at the IMU sample nearest to the epoch (``tau`` = epoch time - sample time,
|tau| <= half an IMU period)::

    z = p + v tau + R Exp(w tau) l_g + e,   e ~ N(0, cov / weight)   (GnssEpochs)
    H = [I, tau I, -[R Exp(w tau) l_g]x, 0 ..., R Exp(w tau)]

Robust update (no lock-out).  NIS = nu^T S^-1 nu with S = H P H^T + lam R.  A fix with NIS
up to ``solver.kalman.gate_chi2`` (default 16.27 = chi-square 3 dof, 99.9 %) gets weight 1, beyond
it ``w = (gate / NIS)^2`` (:func:`robust_weight`; the update uses R / w): large innovations are
down-weighted, never discarded, and their pull on the filter falls with their size.  A run of
down-weighted fixes that began with a jump of the fixes (velocity test below failed) is an
offset stretch (multipath, a wrong fix): while its fixes stay nearer the run's first innovation
b than the filter, their weight does not grow and their covariance gets OFFSET_COV_FACTOR
b b^T (100) added, so a filter coasting through it (its covariance growing) is not drawn onto
the offset, while the other directions still inform it; a jump back into agreement (velocity
test failed, NIS within the gate) ends it.  Which of "the fix is off" and "the filter is off"
holds is decided from two statistics:

* the velocity test VT = dv^T Cv^-1 dv, dv = (nu_e - eps_{e-1}) / dt: the fix displacement since
  the previous epoch against the filter's (eps: post-fit residual), Cv from both fixes'
  covariances, the process noise in between and the previous velocity covariance;
* the growth of the innovation: a velocity error that arose before fix e-1 (a shock, a
  vibration burst) makes nu_e grow along nu_{e-1} (ratio >= GROWTH_MIN = 1.5, the rest within
  the gate); offset fixes keep it, outliers scatter it.

Process-noise inflation (delayed by one epoch): when fix e-1 was down-weighted with VT above
the gate and fix e shows that growth, the filter goes back to the posterior at the epoch
before e-1, multiplies the process noise of that interval by alpha (the factor that makes the
NIS of fix e-1 equal to 3, at most ALPHA_MAX = 1e4), and runs again with fix e-1 at full
weight.  The position, velocity and attitude errors are thus taken up by the interval where
they arose, and the smoother (which re-propagates with the same factors) spreads them there.

Re-initialisation: after RESET_EPOCHS = 3 consecutive epochs failing the gate and the velocity
test with a consistent implied velocity error (and no inflation explaining them), the filter
is re-initialised from the fixes: covariance added (also stored in the smoother's prior, so the
smoother does not carry the inconsistent past across): position nu nu^T + lam R, velocity
dv dv^T + Cv, tilt sigma |dv| / (g T) (T: time since the run began) clipped to 0.5..5 deg, heading
at least 1 deg, biases 0.3 x their turn-on sigmas; then the fix at full weight and a velocity
pseudo-measurement dv with covariance Cv.  Position offset of the fixes (velocity consistent)
for ``solver.kalman.max_rejections`` epochs and at least OFFSET_ACCEPT_S = 15 s: the position
covariance is inflated by nu nu^T and the fix used (an accepted offset, e.g. a wrong ambiguity
fix that persists); shorter stretches (multipath) are bridged by the IMU.  The inflation and the
re-initialisation belong to the main filter; the heading bank down-weights, accepts offsets and
adapts its noise.  Joseph-form updates.

Adaptive noise (covariance matching over blocks of ADAPT_BLOCK = 5 epochs; per filter, so the
heading bank learns too and the main filter starts from the chosen hypothesis' factors):
``q`` scales the IMU white-noise PSD (imu.*_noise_density^2; bias random walks unscaled),
``lam`` the GNSS covariance.  Per block: r = mean(min(NIS, gate)) / 3, b = mean tr(S^-1 B)
(B: the process-noise part of H P H^T since the previous fix), c1 = lag-1 correlation of the
whitened innovations; band = 2 sqrt(2 / (3 n)).  r > 1 + band: with c1 >= 0.4 (a lagging filter:
Q too small) q *= sqrt(1 + 3 (r - 1) / b), at most x 10 per block, else lam *= sqrt(r);
r < 1 - band: lam back towards 1 first, then q down.  Bounds: q in [1, 1e4] (the datasheet is
the lower limit, up to 100 x the densities), lam in [1, 25] (a fix is never trusted more than
its receiver says; sigma up to x 5).  Fixes judged outliers (NIS above the gate, VT below) are
not counted.

Quality checks (``stats["checks"]``, :class:`~kls_fusion.types.Check` dicts):

* ``kalman.gnss_agreement``: RMS over the used fixes (weight >= 0.5) of the smoothed antenna
  minus the fix, normalized by the fix's reported covariance (sqrt(r^T R^-1 r / 3)); about
  0.7..1.05 on consistent data; warn above 1.3, fail above 2.0 (fail too when no fix is used);
* ``kalman.gnss_disagreement``: fraction of all fixes (used or not) more than 5 normalized sigma
  from the smoothed antenna; warn above 10 %, fail above 20 % (a trajectory that followed a
  wrong stretch, or left the fixes, cannot hide behind the fixes it down-weighted);
* ``kalman.downweighted_fraction``: fraction of fixes at weight < 0.5; warn above 20 %, fail
  above 50 %;
* ``kalman.resets``: warn on any re-initialisation or accepted offset;
* ``kalman.noise_adaptation``: warn when q or lam reached its upper bound (the configured noise
  is far from the data's).

Prediction runs between "nodes": the IMU samples nearest to GNSS epochs, plus extra nodes so
that no interval exceeds ``solver.kalman.max_interval_s`` (GNSS outages are bridged by prediction).
The nominal trajectory of an interval is integrated vectorized (biases are constant between
updates); only the covariance recursion loops over IMU samples.

Smoother (RTS, memory-conscious; process noise of interval k scaled by its factor q alpha): the forward pass stores the nominal trajectory at every IMU
sample (prior between nodes, posterior at nodes) and, per node, the prior and posterior
covariance and the update correction.  The backward pass re-propagates each interval's
covariance from the stored nominal and applies, for every sample j of interval k,
``dx_j = P_j Phi(k+1, j)^T P_{k+1|k}^-1 dx_{k+1}`` and
``P^s_j = P_j + G_j (P^s_{k+1} - P_{k+1|k}) G_j^T`` (the composition of the one-step RTS gains
when no measurement lies in between), vectorized over the samples of the interval.
Memory: about 75 floats per IMU sample (nominal state, smoothed correction, 6x6 pose
covariance) + 2 N^2 per node: about 130 MB for 7 min at 400 Hz with 7 Hz GNSS and N = 24.

Initial alignment (no heading needed): :mod:`kls_fusion.estimation.inertial.alignment` gives roll/pitch
(static start: averaged gyro-compensated accelerometer; otherwise the closed-form in-motion
match of the double-integrated IMU to the GNSS track) and a coarse heading.  A bank of
``solver.kalman.heading_hypotheses`` filters with headings spread evenly over the circle (the
first at the coarse heading) runs, vectorized, over the first ``solver.kalman.alignment_window_s``
(longer, up to 4 windows, while the likelihood margin is not decisive, e.g. during a
standstill with a fixed head) and is scored by the GNSS innovation likelihood; hopeless
hypotheses are pruned on the way; the main filter restarts from the best hypothesis'
initial state.  Frame angles (encoder) are optional; they only give the reported
base heading.

Time: the IMU physical sample time is the stamp minus imu.delay_s; GNSS stamps are taken as
exact.  Inside, float64 seconds relative to the first IMU sample's physical time.
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import DataError
from kls_fusion.estimation.calibration.priors import gyro_bias_prior, gyro_scale_prior
from kls_fusion.estimation.inertial import alignment as al
from kls_fusion.estimation.inertial.standstill import base_rate_at_nodes
from kls_fusion.estimation.inertial.strapdown import correct_imu, gravity_gradient, propagate
from kls_fusion.estimation.spline.bias_model import bias_process_density
from kls_fusion.evaluation.quality import graded
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import earth_rate_enu, gravity_enu
from kls_fusion.geometry.head import head_model
from kls_fusion.types import FAIL, PASS, WARN, Check, FrameAngles, ImuSamples, PoseSamples

if TYPE_CHECKING:
    from kls_fusion.estimation.inertial.preprocess import GnssEpochs
    from kls_fusion.estimation.inertial.standstill import Standstill
    from kls_fusion.geometry.local_frame import LocalFrame

__all__ = ["KalmanResult", "KalmanWarning", "StateLayout", "kalman_initialise"]

COARSE_WINDOW_S = 10.0  # span of the closed-form in-motion alignment
INIT_FIT_S = 2.0  # span of epochs for the initial position/velocity of each hypothesis
GAP_FACTOR = 3.0  # an IMU step longer than this many nominal periods is a gap
EPOCH_MAX_OFFSET_S = 0.02  # an epoch farther than this from every IMU sample is not used
PRUNE_CHECK_S = 2.0  # how often the heading bank drops hopeless hypotheses
PRUNE_SCORE = 500.0  # score excess (negative log-likelihood units) of a dropped hypothesis
AMBIGUOUS_MARGIN = 10.0  # below this likelihood margin the chosen heading is reported ambiguous
DECISIVE_MARGIN = 50.0  # the bank stops at the end of its window once the margin reaches this
MAX_WINDOW_FACTOR = 4.0  # ... else it goes on up to this many windows
# robust update and adaptive noise (module docstring)
ADAPT_BLOCK = 5  # epochs per block of the noise adaptation
Q_MAX = 1.0e4  # largest factor of the IMU white-noise PSD (100 x the noise densities)
Q_STEP_MAX = 10.0  # largest change of that factor in one block
R_MIN, R_MAX = 1.0, 25.0  # bounds of the factor of the GNSS covariance (sigma x 1 .. x 5: never tighter)
LAG1_Q_BLAME = 0.4  # lag-1 correlation of the whitened innovations above which excess NIS is put on Q, else on R
ALPHA_MAX = 1.0e4  # largest process-noise inflation of one epoch interval (100 x the noise densities)
VT_MAX_DT_S = 5.0  # the velocity test needs the previous epoch within this many seconds
OFFSET_COV_FACTOR = 100.0  # a fix of an offset stretch gets (this x offset offset^T) added to its covariance
GROWTH_MIN = 1.5  # the next innovation, along the previous one, is at least this many times it: an inflation
RESET_EPOCHS = 3  # consecutive epochs failing the position gate and the velocity test: re-initialise
OFFSET_ACCEPT_S = 15.0  # a position offset of the fixes (velocity consistent) is taken up after this long
RESET_TILT_MIN_DEG, RESET_TILT_MAX_DEG, RESET_YAW_MIN_DEG = 0.5, 5.0, 1.0  # attitude sigma added at a reset
USED_WEIGHT = 0.5  # a fix of at least this weight counts as used
AGREE_WARN, AGREE_FAIL = 1.3, 2.0  # kalman.gnss_agreement: normalized RMS of smoothed antenna - used fixes
DOWN_WARN, DOWN_FAIL = 0.2, 0.5  # kalman.downweighted_fraction
FAR_SIGMA = 5.0  # kalman.gnss_disagreement: a fix this many (normalized) sigma from the smoothed antenna is far
FAR_WARN, FAR_FAIL = 0.1, 0.2  # ... warn / fail above these fractions of all fixes
RESET_BIAS_FRACTION = 0.3  # bias sigma added at a reset, as a fraction of the turn-on sigma


class KalmanWarning(UserWarning):
    """Data problems the filter works around (IMU gaps, ambiguous heading)."""


@dataclass(frozen=True)
class StateLayout:
    """Positions of the error-state blocks; ``None`` for blocks not estimated.  ``n``: dimension."""

    p: slice
    v: slice
    th: slice
    bg: slice
    ba: slice
    sg: slice | None
    sa: slice | None
    lg: slice | None
    n: int

    @classmethod
    def build(cls, *, estimate_scale: bool, estimate_lever_arm: bool) -> StateLayout:
        """15 core states, + 6 scale factors, + 3 lever-arm states."""
        n = 15
        sg = sa = lg = None
        if estimate_scale:
            sg, sa = slice(n, n + 3), slice(n + 3, n + 6)
            n += 6
        if estimate_lever_arm:
            lg = slice(n, n + 3)
            n += 3
        return cls(slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), sg, sa, lg, n)


@dataclass(frozen=True, eq=False)
class KalmanResult:
    """Output of :func:`kalman_initialise` (smoothed unless named otherwise).

    poses: pose of imu in map at the covered IMU samples (``t_ns`` = stamp - imu.delay_s),
    ``cov`` (n, 6, 6) in ROS order (x, y, z, rotX, rotY, rotZ), rotations about map axes.
    velocity (n, 3) m/s map; gyro_bias (n, 3) rad/s, accel_bias (n, 3) m/s^2 (imu axes);
    sigma_position (n, 3) m, sigma_velocity (n, 3) m/s, sigma_attitude (n, 3) rad (about
    map E, N, U: the last is the heading sigma).  gyro_scale, accel_scale (3,) and sigmas
    (None unless estimated); lever_arm (3,) imu axes m and sigma (the prior if not estimated,
    sigma None).  forward: the filter-only poses (no smoothing).  imu_index (n,): indices of
    the covered samples in the input ImuSamples (the run starts at the first usable epoch).
    alignment: heading hypotheses and scores, chosen heading, method; stats: epoch counts
    (``epochs_used``: weight >= 0.5; ``epochs_downweighted`` / ``rejected``: weight < 1, with NIS
    and weight; ``epochs_inflated``, ``resets``, ``offsets_accepted``, ``events``), NIS statistics
    (``nis_median``, ``nis_p95`` at first evaluation, ``nis_mean`` of full-weight fixes),
    ``adaptive`` factors, ``gnss_agreement`` (smoothed antenna - fix over the reported sigma),
    ``checks``, gaps, timings.
    """

    poses: PoseSamples
    velocity: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    sigma_position: np.ndarray
    sigma_velocity: np.ndarray
    sigma_attitude: np.ndarray
    lever_arm: np.ndarray
    sigma_lever_arm: np.ndarray | None
    gyro_scale: np.ndarray | None
    sigma_gyro_scale: np.ndarray | None
    accel_scale: np.ndarray | None
    sigma_accel_scale: np.ndarray | None
    forward: PoseSamples
    imu_index: np.ndarray
    alignment: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- model


@dataclass(frozen=True, eq=False)
class _Model:
    layout: StateLayout
    origin_lla: np.ndarray
    w_ie: np.ndarray  # (3,) rad/s map
    G: np.ndarray  # (3, 3) gravity gradient
    C: np.ndarray  # -2 [w_ie]x
    W: np.ndarray  # -[w_ie]x
    Q1: np.ndarray  # discrete white noise Qw(dt) = Q1 dt + Q2 dt^2 + Q3 dt^3 (IMU noise densities)
    Q2: np.ndarray
    Q3: np.ndarray
    Qb: np.ndarray  # bias random walk: Qb dt
    gate: float
    max_rejections: int
    g: float  # m/s^2, gravity magnitude at the origin
    gyro_on: float  # turn-on bias sigmas (rad/s, m/s^2): floors of a re-initialisation
    accel_on: float

    def qd_parts(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """White-noise and bias parts (m, N, N) of the discrete noise of steps dt (m,); (N, N) when equal."""
        if dt.shape[0] and np.ptp(dt) <= 1e-9 * dt[0]:
            d = float(dt.mean())
            return self.Q1 * d + self.Q2 * d * d + self.Q3 * d * d * d, self.Qb * d
        d3 = dt[:, None, None]
        return self.Q1 * d3 + self.Q2 * d3 * d3 + self.Q3 * d3 * d3 * d3, self.Qb * d3

    def qd(self, dt: np.ndarray, q: float = 1.0) -> np.ndarray:
        """Discrete process noise ((m,) N, N) of steps dt (m,), the white part scaled by ``q``."""
        Qw, Qb = self.qd_parts(dt)
        out: np.ndarray = q * Qw + Qb
        return out


def _model(cfg: Config, origin_lla: np.ndarray) -> _Model:
    layout = StateLayout.build(estimate_scale=cfg.imu.estimate_scale, estimate_lever_arm=cfg.extrinsics.estimate_l_gnss)
    w_ie = earth_rate_enu(np.radians(origin_lla[0]))
    imu = cfg.imu
    q_a, q_g = imu.accel.noise_density**2, imu.gyro.noise_density**2
    q_bg = bias_process_density(imu.gyro.bias_random_walk, imu.gyro.bias_instability) ** 2
    q_ba = bias_process_density(imu.accel.bias_random_walk, imu.accel.bias_instability) ** 2
    N = layout.n
    I3 = np.eye(3)
    Q1, Q2, Q3, Qb = np.zeros((N, N)), np.zeros((N, N)), np.zeros((N, N)), np.zeros((N, N))
    Q1[layout.v, layout.v] = q_a * I3
    Q1[layout.th, layout.th] = q_g * I3
    Qb[layout.bg, layout.bg] = q_bg * I3
    Qb[layout.ba, layout.ba] = q_ba * I3
    Q2[layout.p, layout.v] = Q2[layout.v, layout.p] = 0.5 * q_a * I3
    Q3[layout.p, layout.p] = q_a / 3.0 * I3
    Wx = so3.hat(w_ie)
    return _Model(
        layout=layout,
        origin_lla=np.asarray(origin_lla, dtype=float),
        w_ie=w_ie,
        G=gravity_gradient(origin_lla),
        C=-2.0 * Wx,
        W=-Wx,
        Q1=Q1,
        Q2=Q2,
        Q3=Q3,
        Qb=Qb,
        gate=float(cfg.solver.kalman.gate_chi2),
        max_rejections=int(cfg.solver.kalman.max_rejections),
        g=float(np.linalg.norm(gravity_enu(np.zeros((1, 3)), np.asarray(origin_lla, dtype=float))[0])),
        gyro_on=float(imu.gyro.turn_on_bias_sigma),
        accel_on=float(imu.accel.turn_on_bias_sigma),
    )


def _transitions(
    R: np.ndarray,
    f_map: np.ndarray,
    omega: np.ndarray,
    f: np.ndarray,
    dt: np.ndarray,
    sg: np.ndarray,
    sa: np.ndarray,
    model: _Model,
) -> np.ndarray:
    """Per-step error transitions Phi (H, m, N, N) along a nominal trajectory.

    R (H, m+1, 3, 3) R_map_imu; f_map (H, m+1, 3) = R f; omega, f (H, m+1, 3) corrected
    rate and specific force (imu axes); dt (m,) s; sg, sa (H, 3) scale estimates.
    """
    L = model.layout
    H, m1 = R.shape[:2]
    m = m1 - 1
    N = L.n
    R0, R1 = R[:, :-1], R[:, 1:]
    Rbar = 0.5 * (R0 + R1)
    A = -so3.hat(0.5 * (f_map[:, :-1] + f_map[:, 1:]))
    Dg = (1.0 / (1.0 + sg))[:, None, None, :]
    Da = (1.0 / (1.0 + sa))[:, None, None, :]
    F_th_bg = -Rbar * Dg
    F_v_ba = -Rbar * Da
    d1 = dt[None, :, None, None]
    d2 = 0.5 * d1 * d1
    Phi = np.zeros((H, m, N, N))
    np.einsum("...ii->...i", Phi)[...] = 1.0
    I3 = np.eye(3)
    Phi[..., L.p, L.v] = d1 * I3
    Phi[..., L.p, L.th] = d2 * A
    Phi[..., L.p, L.ba] = d2 * F_v_ba
    Phi[..., L.v, L.p] = d1 * model.G
    Phi[..., L.v, L.v] += d1 * model.C
    Phi[..., L.v, L.th] = d1 * A
    Phi[..., L.v, L.bg] = d2 * (A @ F_th_bg)
    Phi[..., L.v, L.ba] = d1 * F_v_ba
    Phi[..., L.th, L.th] += d1 * model.W
    Phi[..., L.th, L.bg] = d1 * F_th_bg
    if L.sg is not None and L.sa is not None:
        F_th_sg = -0.5 * (R0 * omega[:, :-1, None, :] + R1 * omega[:, 1:, None, :]) * Dg
        F_v_sa = -0.5 * (R0 * f[:, :-1, None, :] + R1 * f[:, 1:, None, :]) * Da
        Phi[..., L.th, L.sg] = d1 * F_th_sg
        Phi[..., L.v, L.sg] = d2 * (A @ F_th_sg)
        Phi[..., L.v, L.sa] = d1 * F_v_sa
        Phi[..., L.p, L.sa] = d2 * F_v_sa
    return Phi


def _propagate_covariance(
    P: np.ndarray, Phi: np.ndarray, Qw: np.ndarray, Qb: np.ndarray, q: np.ndarray, PQ: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """P (H, N, N) through the steps Phi (H, m, N, N) with noise ``q_h Qw + Qb`` (Qw, Qb: ((m,) N, N),
    q (H,)): the IMU-rate loop.  PQ (H, 9, 9), optional: the process-noise part of the leading
    (p, v, th) block, propagated with the leading block of Phi and the white noise only (the
    bias noise of one interval is negligible there).  Returns (P, PQ)."""
    m = Phi.shape[1]
    qh = np.asarray(q, dtype=float)[:, None, None]
    const = Qw.ndim == 2
    if const:
        Qh, Q9 = qh * Qw + Qb, qh * Qw[:9, :9]
    if Phi.shape[0] == 1:  # the main filter: 2-D products are faster
        F2, q0 = Phi[0], float(qh[0, 0, 0])
        P2 = P[0]
        PQ2 = None if PQ is None else PQ[0]
        for j in range(m):
            Fj = F2[j]
            P2 = Fj @ P2 @ Fj.T + (Qh[0] if const else q0 * Qw[j] + Qb[j])
            if PQ2 is not None:
                F9 = Fj[:9, :9]
                PQ2 = F9 @ PQ2 @ F9.T + (Q9[0] if const else q0 * Qw[j, :9, :9])
        return P2[None], None if PQ2 is None else PQ2[None]
    for j in range(m):
        Fj = Phi[:, j]
        P = Fj @ P @ np.swapaxes(Fj, -1, -2) + (Qh if const else qh * Qw[j] + Qb[j])
        if PQ is not None:
            F9 = Fj[:, :9, :9]
            PQ = F9 @ PQ @ np.swapaxes(F9, -1, -2) + (Q9 if const else qh * Qw[j, :9, :9])
    return P, PQ


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True, eq=False)
class _Inputs:
    t: np.ndarray  # (n,) s, IMU physical time relative to t_ref_ns
    gyro: np.ndarray
    accel: np.ndarray
    t_ref_ns: int
    delay_ns: int
    t_g: np.ndarray  # (E,) s, used epochs, time-sorted
    z: np.ndarray  # (E, 3) antenna ENU
    Rm: np.ndarray  # (E, 3, 3) cov / weight
    epoch_id: np.ndarray  # (E,) index into the input GnssEpochs
    nodes: np.ndarray  # (K,) sample indices
    node_first: np.ndarray  # (K+1,) epochs of node k: node_first[k]:node_first[k+1]
    zupt: np.ndarray | None = None  # (K,) bool: node at standstill (zero-velocity update), or None
    l_base_imu: np.ndarray | None = None  # (3,) m imu origin from the base origin on the axis (imu axes)
    zupt_var: float = 0.0  # (m/s)^2 per axis
    zaru: np.ndarray | None = None  # (K, 3) rad/s: the gyro less the head's rate, mean about each node, or None
    zaru_var: np.ndarray | None = None  # (K, 3) (rad/s)^2: its variance


def _prepare_inputs(imu: ImuSamples, epochs: GnssEpochs, cfg: Config) -> tuple[_Inputs, dict[str, Any]]:
    topic_imu, topic_gnss = cfg.topics.imu, cfg.topics.gnss
    n = len(imu)
    if n < 2:
        raise DataError(f"topic {topic_imu}: {n} IMU samples, the Kalman filter needs at least 2")
    dt_ns = np.diff(imu.t_ns)
    bad = np.flatnonzero(dt_ns <= 0)
    if bad.size:
        raise DataError(
            f"topic {topic_imu}: IMU stamps not strictly increasing at t={int(imu.t_ns[bad[0] + 1])} ns "
            "(run estimation.preprocess.prepare_imu first)"
        )
    if not (np.all(np.isfinite(imu.gyro)) and np.all(np.isfinite(imu.accel))):
        raise DataError(f"topic {topic_imu}: non-finite IMU samples (run prepare_imu first)")
    delay_ns = int(round(cfg.imu.delay_s * 1e9))
    t_ref_ns = int(imu.t_ns[0]) - delay_ns
    t = (imu.t_ns - delay_ns - t_ref_ns).astype(np.float64) * 1e-9
    dt = np.diff(t)
    dt_nom = float(np.median(dt))
    gap_idx = np.flatnonzero(dt > GAP_FACTOR * dt_nom)
    gaps = [{"t_start_ns": int(imu.t_ns[i]), "length_s": float(dt[i])} for i in gap_idx]
    if gap_idx.size:
        longest = float(dt[gap_idx].max())
        warnings.warn(
            KalmanWarning(
                f"topic {topic_imu}: {gap_idx.size} IMU gap(s), longest {longest:.3f} s at "
                f"t={gaps[int(np.argmax(dt[gap_idx]))]['t_start_ns']} ns; integrated across by linear interpolation"
            ),
            stacklevel=3,
        )

    if len(epochs) == 0:
        raise DataError(f"topic {topic_gnss}: no GNSS epochs; the Kalman filter needs GNSS")
    keep = np.asarray(epochs.keep, dtype=bool) & (np.asarray(epochs.weight, dtype=float) > 0)
    keep &= np.all(np.isfinite(epochs.enu), axis=1) & np.all(np.isfinite(epochs.cov.reshape(-1, 9)), axis=1)
    order = np.argsort(epochs.t_ns, kind="stable")
    ids = order[keep[order]]
    if ids.size == 0:
        raise DataError(f"topic {topic_gnss}: none of {len(epochs)} GNSS epochs is usable (keep/weight)")
    t_g = (epochs.t_ns[ids] - t_ref_ns).astype(np.float64) * 1e-9
    inside = (t_g >= t[0] - 0.5 * dt_nom) & (t_g <= t[-1] + 0.5 * dt_nom)
    j = np.clip(np.searchsorted(t, t_g), 1, n - 1)
    j = np.where(np.abs(t_g - t[j - 1]) <= np.abs(t[j] - t_g), j - 1, j)
    near = np.abs(t_g - t[j]) <= max(EPOCH_MAX_OFFSET_S, dt_nom)
    use = inside & near
    stats = {
        "epochs_in": int(len(epochs)),
        "epochs_kept": int(ids.size),
        "epochs_outside_imu": int(np.count_nonzero(~inside)),
        "epochs_in_imu_gaps": int(np.count_nonzero(inside & ~near)),
        "imu_gaps": gaps,
        "imu_rate_hz": 1.0 / dt_nom,
    }
    if not np.any(use):
        raise DataError(
            f"topic {topic_gnss}: no GNSS epoch within the IMU time span "
            f"[{int(imu.t_ns[0])}, {int(imu.t_ns[-1])}] ns"
        )
    ids, t_g, j = ids[use], t_g[use], j[use]
    j0 = int(j[0])
    if j0 >= n - 1:
        raise DataError(f"topic {topic_gnss}: the first usable GNSS epoch is at the end of the IMU data")
    w = np.asarray(epochs.weight, dtype=float)[ids]
    Rm = np.asarray(epochs.cov, dtype=float)[ids] / w[:, None, None]
    z = np.asarray(epochs.enu, dtype=float)[ids]

    nodes = np.unique(np.concatenate([[j0, n - 1], j]))
    max_int = max(float(cfg.solver.kalman.max_interval_s), 2.0 * dt_nom)
    span = t[nodes[1:]] - t[nodes[:-1]]
    extra = []
    for a in np.flatnonzero(span > max_int):
        lo, hi = int(nodes[a]), int(nodes[a + 1])
        k = int(np.ceil((t[hi] - t[lo]) / max_int))
        cut = np.searchsorted(t, t[lo] + max_int * np.arange(1, k))
        extra.append(cut[(cut > lo) & (cut < hi)])
    if extra:
        nodes = np.unique(np.concatenate([nodes, *extra]))
    node_of_epoch = np.searchsorted(nodes, j)
    node_first = np.searchsorted(node_of_epoch, np.arange(nodes.shape[0] + 1))
    outages = np.flatnonzero(np.diff(t_g) > 1.0)
    stats["gnss_outages"] = [
        {"t_start_ns": int(epochs.t_ns[ids[i]]), "length_s": float(t_g[i + 1] - t_g[i])} for i in outages
    ]
    stats["epochs_used_for_filter"] = int(ids.size)
    stats["nodes"] = int(nodes.shape[0])
    inp = _Inputs(t, np.asarray(imu.gyro, float), np.asarray(imu.accel, float), t_ref_ns, delay_ns,
                  t_g, z, Rm, ids, nodes, node_first)
    return inp, stats


# ----------------------------------------------------------------------------- filter bank


class _Bank:
    """H filters in parallel: nominal states (H, ...), covariances (H, N, N) and the robust /
    adaptive state of each filter (see the module docstring)."""

    def __init__(self, R: np.ndarray, v: np.ndarray, p: np.ndarray, bg: np.ndarray, ba: np.ndarray,
                 sg: np.ndarray, sa: np.ndarray, lg: np.ndarray, P: np.ndarray) -> None:
        self.R, self.v, self.p = R.copy(), v.copy(), p.copy()
        self.bg, self.ba, self.sg, self.sa, self.lg = bg.copy(), ba.copy(), sg.copy(), sa.copy(), lg.copy()
        self.P = P.copy()
        H = P.shape[0]
        self.PQ: np.ndarray | None = np.zeros((H, 9, 9))  # process-noise part of the (p, v, th) covariance since the last GNSS update
        self.n_rej = np.zeros(H, dtype=int)  # consecutive down-weighted epochs
        self.run_t0 = np.zeros(H)  # time of the first epoch of that run
        self.w_run = np.ones(H)  # smallest weight of that run: the weight of a run does not grow
        self.b_run = np.zeros((H, 3))  # innovation of its first epoch: the offset of the run's fixes
        self.run_jump = np.zeros(H, dtype=bool)  # the run began with a jump of the fixes (velocity test failed)
        self.prev_dv = np.zeros((H, 3))  # velocity error implied at the previous epoch and its covariance
        self.prev_Cv = np.broadcast_to(np.eye(3) * 1e12, (H, 3, 3)).copy()
        self.prev_t = np.full(H, np.nan)  # previous epoch: time, post-fit residual, R, velocity covariance
        self.prev_eps = np.zeros((H, 3))
        self.prev_R = np.zeros((H, 3, 3))
        self.prev_Pvv = np.zeros((H, 3, 3))
        self.ad = _Adaptive(H)

    @property
    def size(self) -> int:
        return int(self.R.shape[0])

    def select(self, index: Any) -> _Bank:
        """The filters ``index`` (int, mask or index array) as a new bank (copies)."""
        s = slice(index, index + 1) if isinstance(index, (int, np.integer)) else index
        b = _Bank(self.R[s], self.v[s], self.p[s], self.bg[s], self.ba[s], self.sg[s], self.sa[s], self.lg[s], self.P[s])
        for name in ("PQ", "n_rej", "run_t0", "w_run", "b_run", "run_jump", "prev_dv", "prev_Cv", "prev_t", "prev_eps",
                     "prev_R", "prev_Pvv"):
            setattr(b, name, getattr(self, name)[s].copy())
        b.ad = self.ad.select(s)
        return b

    def apply(self, dx: np.ndarray, L: StateLayout) -> None:
        self.p += dx[:, L.p]
        self.v += dx[:, L.v]
        self.R = so3.exp(dx[:, L.th]) @ self.R
        self.bg += dx[:, L.bg]
        self.ba += dx[:, L.ba]
        if L.sg is not None and L.sa is not None:
            self.sg += dx[:, L.sg]
            self.sa += dx[:, L.sa]
        if L.lg is not None:
            self.lg += dx[:, L.lg]


class _Adaptive:
    """Adaptive noise factors of H filters and the sums of the current block of epochs.

    q (H,): factor of the IMU white-noise PSD (process noise); lam (H,): factor of the GNSS
    covariance.  A block collects, per filter, the capped NIS, tr(S^-1 B) (B: the process-noise
    part of H P H^T) and the lag-1 products of the whitened innovations.
    """

    def __init__(self, H: int) -> None:
        self.q = np.ones(H)
        self.lam = np.ones(H)
        self.n = np.zeros(H, dtype=int)
        self.sum_y = np.zeros(H)
        self.sum_b = np.zeros(H)
        self.sum_c = np.zeros(H)  # sum of white_e . white_{e-1}
        self.sum_w2 = np.zeros(H)  # sum of |white_e|^2
        self.prev_white = np.zeros((H, 3))
        self.prev_ok = np.zeros(H, dtype=bool)
        self.n_vbad = np.zeros(H, dtype=int)  # consecutive epochs failing the velocity test
        self.blocks = 0

    def select(self, s: Any) -> _Adaptive:
        a = _Adaptive(0)
        for name, val in vars(self).items():
            setattr(a, name, val[s].copy() if isinstance(val, np.ndarray) else val)
        return a

    def feed(self, use: np.ndarray, nis: np.ndarray, b: np.ndarray, white: np.ndarray, gate: float) -> None:
        """Add one epoch (filters ``use``) to the block; close the block after ADAPT_BLOCK epochs."""
        u = use.astype(float)
        self.n += use
        self.sum_y += u * np.minimum(nis, gate)
        self.sum_b += u * b
        pair = use & self.prev_ok
        self.sum_c += np.where(pair, np.einsum("hi,hi->h", white, self.prev_white), 0.0)
        self.sum_w2 += np.where(pair, np.einsum("hi,hi->h", white, white), 0.0)
        self.prev_white = np.where(use[:, None], white, self.prev_white)
        self.prev_ok = np.where(use, True, self.prev_ok)
        done = self.n >= ADAPT_BLOCK
        if np.any(done):
            self._close(done)

    def _close(self, done: np.ndarray) -> None:
        n = np.maximum(self.n, 1)
        r = self.sum_y / (3.0 * n)  # NIS mean / its expectation
        b = np.maximum(self.sum_b / n, 1e-9)
        c1 = np.where(self.sum_w2 > 0, self.sum_c / np.maximum(self.sum_w2, 1e-300), 0.0)
        band = 2.0 * np.sqrt(2.0 / (3.0 * n))
        high, low = done & (r > 1.0 + band), done & (r < 1.0 - band)
        to_r = c1 < LAG1_Q_BLAME  # only positively correlated innovations (a lagging filter) blame Q
        # half steps in log (damped: the block's NIS was collected with the old factors)
        q_up = np.sqrt(np.clip(1.0 + 3.0 * (r - 1.0) / b, 1.0, Q_STEP_MAX**2))
        self.q = np.where(high & ~to_r, self.q * q_up, self.q)
        self.lam = np.where(high & to_r, self.lam * np.sqrt(r), self.lam)
        q_dn = np.sqrt(np.clip(1.0 - 3.0 * (1.0 - r) / b, Q_STEP_MAX**-2, 1.0))
        # too small a NIS: back towards the receiver's sigma first, then towards the datasheet noise
        cut_r = low & ((self.lam > 1.0) | (self.q <= 1.0))
        self.lam = np.where(cut_r, np.maximum(self.lam * np.sqrt(np.maximum(r, 0.25)),
                                              np.where(self.lam > 1.0, 1.0, R_MIN)), self.lam)
        self.q = np.where(low & ~cut_r, self.q * q_dn, self.q)
        self.q = np.clip(self.q, 1.0, Q_MAX)
        self.lam = np.clip(self.lam, R_MIN, R_MAX)
        for name in ("n", "sum_y", "sum_b", "sum_c", "sum_w2"):
            getattr(self, name)[done] = 0
        self.blocks += 1


def _measurement(bank: _Bank, model: _Model, omega_j: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted antenna position h (H, 3) and its Jacobian Hm (H, 3, N) w.r.t. the error state.

    ``h = p + v tau + R Exp(omega_j tau) l_g`` for an epoch tau s after the node sample;
    omega_j (H, 3) corrected body rate at the node.
    """
    L = model.layout
    H, N = bank.size, L.n
    Rg = bank.R @ so3.exp(omega_j * tau)
    r = np.einsum("hij,hj->hi", Rg, bank.lg)
    h = bank.p + bank.v * tau + r
    Hm = np.zeros((H, 3, N))
    Hm[:, :, L.p] = np.eye(3)
    Hm[:, :, L.v] = tau * np.eye(3)
    Hm[:, :, L.th] = -so3.hat(r)
    if L.lg is not None:
        Hm[:, :, L.lg] = Rg
    return h, Hm


@dataclass(eq=False)
class _Prior:
    """Innovation of one epoch against the prior of every filter (before any decision)."""

    h: np.ndarray  # (H, 3)
    Hm: np.ndarray  # (H, 3, N)
    nu: np.ndarray  # (H, 3)
    Rl: np.ndarray  # (H, 3, 3) lam * R
    S: np.ndarray  # (H, 3, 3) H P H^T + lam R
    nis: np.ndarray  # (H,)
    logdet: np.ndarray
    B: np.ndarray  # (H, 3, 3) process-noise part of H P H^T
    vt: np.ndarray  # (H,) velocity test statistic (NaN without a previous epoch)
    dv: np.ndarray  # (H, 3) velocity error of the filter implied by the fix difference, m/s
    Cv: np.ndarray  # (H, 3, 3) its covariance (m/s)^2
    white: np.ndarray  # (H, 3) whitened innovation L^-1 nu (S = L L^T)


def _prior(bank: _Bank, model: _Model, omega_j: np.ndarray, tau: float, t_e: float, z: np.ndarray,
           Rm: np.ndarray) -> _Prior:
    h, Hm = _measurement(bank, model, omega_j, tau)
    nu = z[None, :] - h
    Rl = bank.ad.lam[:, None, None] * Rm[None]
    Ht = np.swapaxes(Hm, 1, 2)
    S = Hm @ bank.P @ Ht + Rl
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    Lc = np.linalg.cholesky(S)
    white = np.linalg.solve(Lc, nu[:, :, None])[:, :, 0]
    nis = np.einsum("hi,hi->h", white, white)
    logdet = 2.0 * np.log(np.diagonal(Lc, axis1=1, axis2=2)).sum(axis=1)
    B = Hm[:, :, :9] @ bank.PQ @ Ht[:, :9, :]
    # velocity test: fix displacement since the previous epoch against the filter's displacement
    dt = t_e - bank.prev_t
    ok = np.isfinite(dt) & (dt > 1e-3) & (dt <= VT_MAX_DT_S)
    dts = np.where(ok, dt, 1.0)
    dv = (nu - bank.prev_eps) / dts[:, None]
    Cd = Rl + bank.prev_R + B + dts[:, None, None] ** 2 * bank.prev_Pvv
    Cv = Cd / (dts**2)[:, None, None]
    vt = np.where(ok, np.einsum("hi,hij,hj->h", dv, np.linalg.inv(Cv), dv), np.nan)
    return _Prior(h, Hm, nu, Rl, S, nis, logdet, B, vt, dv, Cv, white)


def robust_weight(nis: np.ndarray, gate: float) -> np.ndarray:
    """Weight of a GNSS epoch from its NIS: 1 up to the gate, ``(gate / NIS)^2`` beyond (the
    covariance of the fix is divided by it; never 0, so no epoch is discarded)."""
    nis = np.asarray(nis, dtype=float)
    return np.where(nis <= gate, 1.0, (gate / np.maximum(nis, gate)) ** 2)


def _apply_update(bank: _Bank, model: _Model, pr: _Prior, w: np.ndarray,
                  extra: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Joseph-form update of every filter with weight w (H,) (covariance lam R / w, + extra (H, 3, 3)
    if given); returns (dx (H, N), post-fit residual (H, 3))."""
    N = model.layout.n
    Reff = pr.Rl / w[:, None, None]
    if extra is not None:
        Reff = Reff + extra
    PHt = bank.P @ np.swapaxes(pr.Hm, 1, 2)
    S = pr.Hm @ PHt + Reff
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, 1, 2)), 1, 2)
    dx = np.einsum("hni,hi->hn", K, pr.nu)
    IKH = np.eye(N) - K @ pr.Hm
    P = IKH @ bank.P @ np.swapaxes(IKH, 1, 2) + K @ Reff @ np.swapaxes(K, 1, 2)
    bank.P = 0.5 * (P + np.swapaxes(P, 1, 2))
    eps = pr.nu - np.einsum("hij,hj->hi", pr.Hm, dx)
    bank.apply(dx, model.layout)
    return dx, eps


def _velocity_update(bank: _Bank, model: _Model, dv: np.ndarray, Cv: np.ndarray) -> np.ndarray:
    """Pseudo-measurement of the velocity error dv (H, 3) with covariance Cv (a re-initialisation)."""
    return _pseudo_update(bank, model, model.layout.v, dv, Cv)


def _pseudo_update(bank: _Bank, model: _Model, block: slice, dv: np.ndarray, Cv: np.ndarray) -> np.ndarray:
    """Pseudo-measurement of the error of the state block ``block`` (3 states): dv (H, 3), covariance
    Cv (H, 3, 3); returns the correction dx (H, N), applied."""
    L = model.layout
    N = L.n
    Hv = np.zeros((bank.size, 3, N))
    Hv[:, :, block] = np.eye(3)
    PHt = bank.P @ np.swapaxes(Hv, 1, 2)
    S = Hv @ PHt + Cv
    K = np.swapaxes(np.linalg.solve(S, np.swapaxes(PHt, 1, 2)), 1, 2)
    dx = np.einsum("hni,hi->hn", K, dv)
    IKH = np.eye(N) - K @ Hv
    P = IKH @ bank.P @ np.swapaxes(IKH, 1, 2) + K @ Cv @ np.swapaxes(K, 1, 2)
    bank.P = 0.5 * (P + np.swapaxes(P, 1, 2))
    bank.apply(dx, L)
    out: np.ndarray = dx
    return out


def _zupt_update(bank: _Bank, inp: _Inputs, model: _Model, j: int) -> np.ndarray:
    """Zero-velocity update at IMU sample j (standstill): the base does not move, so the imu origin,
    ``l_base_imu`` off the rotation axis, moves at ``R (omega x l)`` (omega the corrected gyro less the
    Earth rate); returns the correction dx (H, N)."""
    omega, _ = correct_imu(inp.gyro[j][None, None], inp.accel[j][None, None], bank.bg, bank.ba, bank.sg, bank.sa)
    w = omega[:, 0] - np.einsum("hji,j->hi", bank.R, model.w_ie)
    lever = np.zeros(3) if inp.l_base_imu is None else inp.l_base_imu
    v_imu = np.einsum("hij,hj->hi", bank.R, np.cross(w, lever))
    Cv = np.broadcast_to(np.eye(3) * inp.zupt_var, (bank.size, 3, 3))
    dx = _velocity_update(bank, model, v_imu - bank.v, Cv)
    if inp.zaru is not None and inp.zaru_var is not None:
        # zero angular rate of the base: the gyro less the head's rate (averaged about the node) and
        # less the Earth's rate is the bias
        k = int(np.searchsorted(inp.nodes, j))
        Cb = np.broadcast_to(np.diag(inp.zaru_var[k]), (bank.size, 3, 3))
        earth = np.einsum("hji,j->hi", bank.R, model.w_ie)
        dx = dx + _pseudo_update(bank, model, model.layout.bg, inp.zaru[k] - earth - bank.bg, Cb)
    return dx


def _reset_inflation(bank: _Bank, model: _Model, pr: _Prior, t_e: float) -> np.ndarray:
    """Covariance (H, N, N) added at a re-initialisation at time t_e (module docstring)."""
    L = model.layout
    H = bank.size
    D = np.zeros((H, L.n, L.n))
    D[:, L.p, L.p] = np.einsum("hi,hj->hij", pr.nu, pr.nu) + pr.Rl
    D[:, L.v, L.v] = np.einsum("hi,hj->hij", pr.dv, pr.dv) + pr.Cv
    span = np.maximum(t_e - np.where(bank.n_rej > 0, bank.run_t0, t_e), 1.0)  # s the filter has been off
    tilt = np.maximum(np.linalg.norm(pr.dv, axis=1) / (model.g * span), np.radians(RESET_TILT_MIN_DEG))
    tilt = np.minimum(tilt, np.radians(RESET_TILT_MAX_DEG))
    yaw = np.maximum(tilt, np.radians(RESET_YAW_MIN_DEG))
    th = np.zeros((H, 3, 3))
    th[:, 0, 0], th[:, 1, 1], th[:, 2, 2] = tilt**2, tilt**2, yaw**2
    D[:, L.th, L.th] = th
    D[:, L.bg, L.bg] = (RESET_BIAS_FRACTION * model.gyro_on) ** 2 * np.eye(3)
    D[:, L.ba, L.ba] = (RESET_BIAS_FRACTION * model.accel_on) ** 2 * np.eye(3)
    return D


def _inflate_factor(pr: _Prior, h: int) -> float:
    """Factor alpha of the process noise since the previous update that makes the NIS of the
    epoch 3 (its expectation): NIS(alpha) = nu^T (S + (alpha - 1) B)^-1 nu, by bisection in log alpha."""
    nu, S, B = pr.nu[h], pr.S[h], pr.B[h]
    def nis(a: float) -> float:
        return float(nu @ np.linalg.solve(S + (a - 1.0) * B, nu))
    if nis(1.0) <= 3.0:
        return 1.0
    if nis(ALPHA_MAX) > 3.0:
        return ALPHA_MAX
    lo, hi = 0.0, np.log(ALPHA_MAX)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if nis(np.exp(mid)) > 3.0:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))


class _Store:
    """What the forward pass keeps for the smoother (a single filter)."""

    def __init__(self, n: int, K: int, N: int) -> None:
        self.R = np.zeros((n, 3, 3))
        self.v = np.zeros((n, 3))
        self.p = np.zeros((n, 3))
        self.R_prior = np.zeros((K, 3, 3))
        self.node_bias = np.zeros((K, 15))  # bg, ba, sg, sa, lg after the update at node k
        self.P_post = np.zeros((K, N, N))
        self.P_prior = np.zeros((K, N, N))
        self.delta = np.zeros((K, N))
        self.qmult = np.ones(K)  # white-noise factor of the interval k -> k+1 (adaptive factor x alpha)
        self.alpha = np.ones(K)  # process-noise inflation of the interval k -> k+1 decided by a rollback


# event codes of the per-epoch record
EV_NONE, EV_INFLATED, EV_RESET, EV_OFFSET = 0, 1, 2, 3


def _new_record(E: int, H: int) -> dict[str, Any]:
    return {
        "score": np.zeros(H),
        "n_scored": 0,
        "nis": np.full(E, np.nan),  # NIS of the final pass (after a process-noise inflation: about 3)
        "nis0": np.full(E, np.nan),  # NIS at the first evaluation of the epoch
        "vt": np.full(E, np.nan),
        "weight": np.zeros(E),
        "event": np.zeros(E, dtype=np.int8),
        "alpha": np.ones(E),
        "q": np.ones(E),
        "lam": np.ones(E),
        "node": np.full(E, -1),
        "tau": np.zeros(E),
        "nu": np.full((E, 3), np.nan),
        "S_diag": np.full((E, 3), np.nan),
        "seen": np.zeros(E, dtype=bool),
        "forced": np.zeros(E, dtype=bool),  # epochs re-run at full weight after an inflation
    }


def _forward(
    bank: _Bank,
    inp: _Inputs,
    model: _Model,
    *,
    k_end: int,
    k_start: int = 0,
    update_first: bool = True,
    store: _Store | None = None,
    score_until: float = -np.inf,
) -> dict[str, Any]:
    """Run the bank from node k_start to node k_end (updates at k_start unless update_first is False).

    Robust weighting, adaptive noise and the offset acceptance for every filter; for the
    main filter (H = 1 with a store) also the delayed process-noise inflation (a rollback of
    one epoch interval) and the re-initialisation.  Returns the score increments (H,) of the
    epochs up to ``score_until`` and, for H = 1, per-epoch records.
    """
    H = bank.size
    L = model.layout
    E = inp.t_g.shape[0]
    rec = _new_record(E, H)
    rec["events"] = []
    main = store is not None and H == 1
    t, nodes = inp.t, inp.nodes
    snap_last: tuple[int, _Bank] | None = None  # posterior at the last epoch node
    pending: dict[str, Any] | None = None  # a down-weighted epoch that failed the velocity test
    k = k_start
    skip_updates = not update_first
    while k <= k_end:
        j = int(nodes[k])
        delta = np.zeros((H, L.n))
        e0, e1 = int(inp.node_first[k]), int(inp.node_first[k + 1])
        if skip_updates:
            e0 = e1
        skip_updates = False
        rolled = False
        for e in range(e0, e1):
            omega_j, _ = correct_imu(inp.gyro[j][None, None], inp.accel[j][None, None], bank.bg, bank.ba, bank.sg, bank.sa)
            tau = float(inp.t_g[e] - t[j])
            t_e = float(inp.t_g[e])
            pr = _prior(bank, model, omega_j[:, 0], tau, t_e, inp.z[e], inp.Rm[e])
            first_seen = not rec["seen"][e]
            forced = rec["forced"][e] & np.ones(H, dtype=bool)
            bad = (pr.nis > model.gate) & ~forced
            vbad = np.nan_to_num(pr.vt, nan=0.0) > model.gate
            # the velocity error implied now agrees with the one implied at the previous epoch
            ddv = pr.dv - bank.prev_dv
            vcons = np.einsum("hi,hij,hj->h", ddv, np.linalg.inv(pr.Cv + bank.prev_Cv), ddv) <= model.gate
            grow = vbad & ~forced & (vcons | (bank.ad.n_vbad == 0))
            n_vbad = np.where(grow, bank.ad.n_vbad + first_seen,
                              np.where(forced | (vbad & ~first_seen), bank.ad.n_vbad, 0))
            n_vbad = np.where(vbad & ~forced & ~grow, 1, n_vbad)
            roll = False
            if main and pending is not None and bad[0] and pending["epoch"] == e - 1:
                # a velocity error that arose before the previous fix: the innovation grows along
                # the previous one (offset fixes keep it, outliers scatter it)
                Si_prev = np.linalg.solve(pr.S[0], pending["nu"])
                g = float(pr.nu[0] @ Si_prev) / float(pending["nu"] @ Si_prev)
                perp = pr.nu[0] - g * pending["nu"]
                roll = g >= GROWTH_MIN and float(perp @ np.linalg.solve(pr.S[0], perp)) <= model.gate
            if roll and pending is not None and store is not None:
                # two epochs in a row disagree with the filter in a way a larger process noise before the
                # first one explains: re-run from the epoch before it with that noise
                a = pending["alpha"]
                k_snap, snap = pending["snap"]
                store.alpha[k_snap : pending["node"]] *= a
                rec["forced"][e - 1] = True
                rec["alpha"][e - 1] = a
                rec["event"][e - 1] = EV_INFLATED
                rec["events"].append({"kind": "process_noise_inflated", "epoch": e - 1, "t": float(inp.t_g[e - 1]),
                                      "alpha": float(a), "nis": float(pending["nis"])})
                ad = bank.ad
                restored = snap.select(0)
                restored.ad = ad  # the adaptive factors are not rolled back
                bank.__dict__.update(restored.__dict__)
                pending = None
                k = k_snap
                skip_updates = True
                rolled = True
                break
            D = None
            event = np.zeros(H, dtype=np.int8)
            reset = (bad & vbad & (n_vbad >= RESET_EPOCHS)) if main else np.zeros(H, dtype=bool)
            offset = bad & ~reset & (bank.n_rej + 1 >= model.max_rejections) & (
                t_e - np.where(bank.n_rej > 0, bank.run_t0, t_e) >= OFFSET_ACCEPT_S)
            if np.any(reset | offset):
                D = np.zeros((H, L.n, L.n))
                if np.any(reset):
                    D[reset] = _reset_inflation(bank, model, pr, t_e)[reset]
                    event[reset] = EV_RESET
                if np.any(offset):
                    Dp = np.einsum("hi,hj->hij", pr.nu, pr.nu)
                    for h in np.flatnonzero(offset):
                        D[h][L.p, L.p] = Dp[h]
                    event[offset] = EV_OFFSET
                bank.P = bank.P + D
                if store is not None:
                    store.P_prior[k] += D[0]
                pr_used = _prior(bank, model, omega_j[:, 0], tau, t_e, inp.z[e], inp.Rm[e])
                for kind, m in (("reset", reset), ("offset_accepted", offset)):
                    if main and m[0]:
                        rec["events"].append({"kind": kind, "epoch": e, "t": t_e, "nis": float(pr.nis[0]),
                                              "vt": float(np.nan_to_num(pr.vt[0]))})
            else:
                pr_used = pr
            w = robust_weight(pr_used.nis, model.gate)
            # within a run of down-weighted epochs the weight does not grow: a filter coasting through
            # a stretch of offset fixes (its covariance growing) is not drawn onto them
            # a jump of the fixes back into agreement with the filter ends a run of offset fixes
            bank.n_rej = np.where(vbad & ~forced & (pr.nis <= model.gate), 0, bank.n_rej)
            in_run = (bank.n_rej > 0) & bank.run_jump
            d_mode = pr_used.nu - bank.b_run
            closer = np.einsum("hi,hij,hj->h", d_mode, np.linalg.inv(pr_used.S), d_mode) < pr_used.nis
            offset_mode = in_run & ((w < 1.0) | closer)
            w = np.where(offset_mode, np.minimum(w, bank.w_run), w)
            w = np.where(forced | reset | offset, 1.0, w)
            pend = None
            if (main and w[0] < 1.0 and vbad[0] and snap_last is not None and not rec["forced"][e]
                    and not (in_run[0] and closer[0])):  # not a further fix of an offset stretch
                pend = {"epoch": e, "snap": snap_last, "node": k, "alpha": _inflate_factor(pr, 0),
                        "nis": float(pr.nis[0]), "nu": pr.nu[0].copy()}
            # a fix of an offset stretch: its covariance also holds the run's offset, so it tells
            # little along the offset (the filter is not drawn onto it), the rest as usual
            mode = offset_mode & ~(forced | reset | offset)
            extra = np.where(mode[:, None, None], OFFSET_COV_FACTOR * np.einsum("hi,hj->hij", bank.b_run, bank.b_run),
                             0.0)
            dx, eps = _apply_update(bank, model, pr_used, w, extra)
            if np.any(reset):
                m = reset
                dv_dx = _velocity_update(bank, model, np.where(m[:, None], pr.dv, 0.0),
                                         np.where(m[:, None, None], pr.Cv, np.eye(3)[None] * 1e12))
                dx = dx + dv_dx
            delta += dx
            # bookkeeping of the robust state
            low = w < 1.0
            bank.run_t0 = np.where(low & (bank.n_rej == 0), t_e, bank.run_t0)
            start = low & (bank.n_rej == 0)
            bank.b_run = np.where(start[:, None], pr_used.nu, bank.b_run)
            bank.run_jump = np.where(start, vbad, bank.run_jump)
            bank.n_rej = np.where(low, bank.n_rej + 1, 0)
            bank.w_run = np.where(low, w, 1.0)
            bank.prev_dv, bank.prev_Cv = pr.dv, pr.Cv
            bank.ad.n_vbad = np.where(reset, 0, n_vbad)
            bank.prev_t = np.full(H, t_e)
            bank.prev_eps = eps
            bank.prev_R = pr.Rl
            bank.prev_Pvv = bank.P[:, L.v, L.v].copy()
            bank.PQ = np.zeros_like(bank.PQ)
            if main:
                pending = pend
            # adaptation: the first evaluation of an epoch; epochs judged outliers (position off,
            # velocity consistent) do not count
            if first_seen:
                outlier = bad & ~vbad
                bank.ad.feed(~outlier, pr.nis, np.einsum("hij,hji->h", np.linalg.inv(pr.S), pr.B), pr.white, model.gate)
            if inp.t_g[e] <= score_until:
                rec["score"] += al.hypothesis_score(pr.nis, pr.logdet)
                rec["n_scored"] += 1
            if H == 1:
                if first_seen:
                    rec["nis0"][e] = pr.nis[0]
                    rec["vt"][e] = pr.vt[0]
                rec["seen"][e] = True
                rec["nis"][e] = pr_used.nis[0]
                rec["weight"][e] = w[0]
                if event[0]:
                    rec["event"][e] = event[0]
                rec["q"][e], rec["lam"][e] = bank.ad.q[0], bank.ad.lam[0]
                rec["node"][e], rec["tau"][e] = k, tau
                rec["nu"][e] = pr_used.nu[0]
                rec["S_diag"][e] = np.diagonal(pr_used.S[0])
        if rolled:
            continue
        if inp.zupt is not None and inp.zupt[k]:
            delta += _zupt_update(bank, inp, model, j)
        if store is not None:
            store.R[j], store.v[j], store.p[j] = bank.R[0], bank.v[0], bank.p[0]
            store.node_bias[k] = np.concatenate([bank.bg[0], bank.ba[0], bank.sg[0], bank.sa[0], bank.lg[0]])
            store.P_post[k] = bank.P[0]
            store.delta[k] = delta[0]
        if main and e1 > e0:
            snap_last = (k, bank.select(0))
        if k == k_end:
            break
        j1 = int(nodes[k + 1])
        sl = slice(j, j1 + 1)
        omega, f = correct_imu(inp.gyro[sl], inp.accel[sl], bank.bg, bank.ba, bank.sg, bank.sa)
        tr = propagate(bank.R, bank.v, bank.p, t[sl], omega, f, model.origin_lla, model.w_ie)
        dt = np.diff(t[sl])
        Phi = _transitions(tr.R_map_imu, tr.f_map, omega, f, dt, bank.sg, bank.sa, model)
        qk = bank.ad.q * (store.alpha[k] if store is not None else 1.0)
        if store is not None:
            # the interval's factor: the adaptive one times any inflation decided for it
            store.qmult[k] = qk[0]
        Qw, Qb = model.qd_parts(dt)
        bank.P, bank.PQ = _propagate_covariance(bank.P, Phi, Qw, Qb, qk, bank.PQ)
        bank.R, bank.v, bank.p = tr.R_map_imu[:, -1], tr.v_map[:, -1], tr.p_map[:, -1]
        if store is not None:
            store.R[j + 1 : j1 + 1] = tr.R_map_imu[0, 1:]
            store.v[j + 1 : j1 + 1] = tr.v_map[0, 1:]
            store.p[j + 1 : j1 + 1] = tr.p_map[0, 1:]
            store.R_prior[k + 1] = tr.R_map_imu[0, -1]
            store.P_prior[k + 1] = bank.P[0]
        k += 1
    return rec


# ----------------------------------------------------------------------------- smoother


@dataclass(eq=False)
class _Smoothed:
    dx: np.ndarray  # (n, 15) correction of the stored nominal: dp, dv, dth, dbg, dba
    cov6: np.ndarray  # (n, 6, 6) smoothed covariance of (dp, dth)
    var_v: np.ndarray  # (n, 3) smoothed variance of dv
    bias: np.ndarray  # (n, 6) bg, ba of the nominal (per interval)


def _smooth(store: _Store, inp: _Inputs, model: _Model) -> _Smoothed:
    """RTS backward pass over the nodes, with every IMU sample of each interval (module doc)."""
    L = model.layout
    N = L.n
    nodes = inp.nodes
    K = nodes.shape[0]
    n = inp.t.shape[0]
    sel = np.r_[0:3, 6:9]  # dp, dth within the leading 9 states
    dx_all = np.zeros((n, 15))
    cov6 = np.zeros((n, 6, 6))
    var_v = np.zeros((n, 3))
    bias = np.zeros((n, 6))
    last = int(nodes[-1])
    cov6[last] = store.P_post[K - 1][np.ix_(sel, sel)]
    var_v[last] = np.diagonal(store.P_post[K - 1])[3:6]
    bias[last] = store.node_bias[K - 1][:6]
    x_next = np.zeros(N)
    Ps_next = store.P_post[K - 1]
    eye = np.eye(N)
    for k in range(K - 2, -1, -1):
        j0, j1 = int(nodes[k]), int(nodes[k + 1])
        m = j1 - j0
        sl = slice(j0, j1 + 1)
        nb = store.node_bias[k]
        bg, ba, sg, sa = nb[0:3], nb[3:6], nb[6:9], nb[9:12]
        omega, f = correct_imu(inp.gyro[sl], inp.accel[sl], bg, ba, sg, sa)
        R = store.R[sl].copy()
        R[-1] = store.R_prior[k + 1]
        f_map = np.einsum("mij,mj->mi", R, f)
        dt = np.diff(inp.t[sl])
        Phi = _transitions(R[None], f_map[None], omega[None], f[None], dt, sg[None], sa[None], model)[0]
        Qd = model.qd(dt, float(store.qmult[k]))
        Qs = [Qd] * m if Qd.ndim == 2 else Qd
        Pj = np.empty((m, N, N))
        Pj[0] = store.P_post[k]
        for i in range(m - 1):
            Pj[i + 1] = Phi[i] @ Pj[i] @ Phi[i].T + Qs[i]
        Psi = np.empty((m, N, N))
        acc = eye
        for i in range(m - 1, -1, -1):
            acc = acc @ Phi[i]
            Psi[i] = acc
        Pp = store.P_prior[k + 1]
        Pinv = np.linalg.inv(Pp)
        Pinv = 0.5 * (Pinv + Pinv.T)
        x_prior = x_next + store.delta[k + 1]
        zj = np.einsum("mji,j->mi", Psi, Pinv @ x_prior)
        dx = np.einsum("mij,mj->mi", Pj, zj)
        dP = Ps_next - Pp
        Gs = (Pj[:, :9, :] @ np.swapaxes(Psi, 1, 2)) @ Pinv  # (m, 9, N)
        C9 = Pj[:, :9, :9] + Gs @ dP @ np.swapaxes(Gs, 1, 2)
        cov6[j0:j1] = C9[:, sel][:, :, sel]
        var_v[j0:j1] = np.diagonal(C9, axis1=1, axis2=2)[:, 3:6]
        dx_all[j0:j1] = dx[:, :15]
        bias[j0:j1] = nb[:6]
        G0 = Pj[0] @ Psi[0].T @ Pinv
        Ps_next = Pj[0] + G0 @ dP @ G0.T
        Ps_next = 0.5 * (Ps_next + Ps_next.T)
        x_next = dx[0]
    return _Smoothed(dx_all, cov6, var_v, bias)


# ----------------------------------------------------------------------------- alignment


def _initial_covariance(
    model: _Model, cfg: Config, sig_p: float, sig_v: float, sig_tilt: float, sig_yaw: float, sig_bg: np.ndarray
) -> np.ndarray:
    L = model.layout
    d = np.zeros(L.n)
    d[L.p] = sig_p**2
    d[L.v] = sig_v**2
    d[L.th] = [sig_tilt**2, sig_tilt**2, sig_yaw**2]
    d[L.bg] = np.asarray(sig_bg) ** 2
    d[L.ba] = cfg.imu.accel.turn_on_bias_sigma**2
    if L.sg is not None and L.sa is not None:
        d[L.sg] = gyro_scale_prior(cfg.imu.gyro)[1] ** 2
        d[L.sa] = (cfg.imu.accel.scale_sigma_ppm * 1e-6) ** 2
    if L.lg is not None:
        d[L.lg] = cfg.extrinsics.l_gnss_sigma**2
    return np.diag(d)


def _align(inp: _Inputs, model: _Model, cfg: Config) -> tuple[_Bank, np.ndarray, dict[str, Any], float]:
    """Coarse alignment and the bank of heading hypotheses (not yet run); returns (bank, yaws, info, t_end)."""
    t = inp.t
    j0 = int(inp.nodes[0])
    t0 = float(t[j0])
    l_g = np.asarray(cfg.extrinsics.l_gnss, dtype=float)
    H = max(int(cfg.solver.kalman.heading_hypotheses), 1)
    window = float(cfg.solver.kalman.alignment_window_s)
    j_end = int(np.searchsorted(t, t0 + max(COARSE_WINDOW_S, INIT_FIT_S), side="right"))
    js = slice(j0, max(j_end, j0 + 2))
    tau = t[js] - t0
    gyro, accel = inp.gyro[js], inp.accel[js]
    R_rel = al.relative_rotations(tau, gyro)
    c = np.einsum("mij,mj->mi", R_rel, accel)
    in_win = inp.t_g <= t0 + tau[-1]
    tau_g, enu = inp.t_g[in_win] - t0, inp.z[in_win]
    g_map = gravity_enu(enu[:1], model.origin_lla)[0]
    g_norm = float(np.linalg.norm(g_map))
    lever_h = float(np.hypot(l_g[0], l_g[1]))
    n_static = al.detect_static(
        tau, c, g_norm, accel_std=cfg.solver.kalman.static_accel_std, min_duration_s=1.0,
        antenna_t=tau_g, antenna_enu=enu, lever_h=lever_h,
    )
    bg0, sig_bg = gyro_bias_prior(cfg.imu.gyro)  # the configured prior (kls-fusion calibrate's)
    bias_sigma = sig_bg.copy()
    near = np.clip(np.searchsorted(tau, tau_g), 1, tau.shape[0] - 1)
    near = np.where(np.abs(tau_g - tau[near - 1]) <= np.abs(tau[near] - tau_g), near - 1, near)  # nearest sample
    if n_static:
        dur = float(tau[n_static - 1])
        c_mean = c[:n_static].mean(axis=0)
        R_tilt = al.tilt_from_gravity(c_mean)
        g_rate = gyro[:n_static]
        if np.linalg.norm(g_rate.mean(axis=0)) < 0.02 and np.max(np.std(g_rate, axis=0)) < 0.05:
            # static and not turning: the mean rate is bias + Earth rate; only its vertical part is known
            w_up = R_tilt.T @ np.array([0.0, 0.0, model.w_ie[2]])
            static_bg = g_rate.mean(axis=0) - w_up
            static_sig = np.sqrt(np.std(g_rate, axis=0) ** 2 / n_static + model.w_ie[1] ** 2 + (1e-6) ** 2)
            # the static mean combined with the prior, inverse-variance weighted per axis
            w_p, w_s = 1.0 / bias_sigma**2, 1.0 / static_sig**2
            bg0 = (w_p * bg0 + w_s * static_bg) / (w_p + w_s)
            sig_bg = np.minimum(1.0 / np.sqrt(w_p + w_s), bias_sigma)
        sig_tilt = max(cfg.imu.accel.turn_on_bias_sigma / g_norm, np.radians(0.1))
        st = tau_g <= dur
        coarse = al.static_match(c_mean, R_rel[near[st]], enu[st], l_g, dur, sig_tilt)
        sig_p, sig_v = 0.1, 0.05
    elif tau_g.shape[0] >= 4:
        coarse = al.position_match(tau, R_rel, accel, tau_g, enu, l_g, g_map)
        sig_tilt = max(coarse.tilt_sigma, np.radians(2.0))
        sig_p, sig_v = 0.3, 0.3
    else:
        R_tilt = al.tilt_from_gravity(c.mean(axis=0))
        coarse = al.CoarseAlignment(R_tilt, enu[0] - R_tilt @ l_g, np.zeros(3), False, 0.0,
                                    np.radians(5.0), np.pi, np.zeros(3), int(tau_g.shape[0]))
        sig_tilt = np.radians(5.0)
        sig_p, sig_v = 0.5, 1.0
    yaw0 = float(al.yaw_of(coarse.R_map_imu))
    yaws = al.heading_hypotheses(yaw0, H)
    R_h = al.with_yaw(np.broadcast_to(coarse.R_map_imu, (H, 3, 3)), yaws)
    # initial position/velocity of each hypothesis from the first epochs
    fit = tau_g <= (coarse.static_duration_s if coarse.static else INIT_FIT_S)
    if np.count_nonzero(fit) < 2:
        fit = np.arange(tau_g.shape[0]) < 2
    s = al.double_integral(tau, c)
    u = np.einsum("kij,j->ki", R_rel[near[fit]], l_g) + s[near[fit]]
    y = enu[fit] - 0.5 * np.outer(tau_g[fit] ** 2, g_map)
    p_h, v_h = al.fit_initial_pv(R_h, tau_g[fit], y, u, coarse.static)
    # one hypothesis: trust the coarse heading, but not below 5 deg (its sigma ignores lever-arm errors)
    sig_yaw = np.pi / H if H > 1 else float(np.clip(3.0 * coarse.heading_sigma, np.radians(5.0), np.radians(60.0)))
    P0 = _initial_covariance(model, cfg, sig_p, sig_v, sig_tilt, sig_yaw, sig_bg)
    z3 = np.zeros((H, 3))
    sg0 = np.broadcast_to(gyro_scale_prior(cfg.imu.gyro)[0], (H, 3))  # the configured prior (fixed or estimated)
    bank = _Bank(R_h, v_h, p_h, np.broadcast_to(bg0, (H, 3)), z3, sg0, z3,
                 np.broadcast_to(l_g, (H, 3)), np.broadcast_to(P0, (H,) + P0.shape))
    roll, pitch, _ = so3.matrix_to_euler_zyx(coarse.R_map_imu)
    info = {
        "method": coarse.method,
        "static": bool(coarse.static),
        "static_duration_s": float(coarse.static_duration_s),
        "coarse_roll_deg": float(np.degrees(roll)),
        "coarse_pitch_deg": float(np.degrees(pitch)),
        "coarse_yaw_deg": float(np.degrees(yaw0)),
        "coarse_heading_sigma_deg": float(np.degrees(coarse.heading_sigma)),
        "coarse_tilt_sigma_deg": float(np.degrees(sig_tilt)),
        "gyro_bias_from_static": bool(np.any(sig_bg < bias_sigma)),
        "window_s": window,
        "hypotheses_deg": [float(np.degrees(y)) for y in yaws],
        "initial_sigma_yaw_deg": float(np.degrees(sig_yaw)),
    }
    return bank, yaws, info, t0 + window


# ----------------------------------------------------------------------------- public API


def kalman_initialise(
    imu: ImuSamples,
    epochs: GnssEpochs,
    frame_angles: FrameAngles | None,
    cfg: Config,
    local_frame: LocalFrame,
    *,
    standstill: Standstill | None = None,
) -> KalmanResult:
    """GNSS/INS filter + RTS smoother with automatic alignment (module docstring).

    Args:
        imu: prepared IMU samples (sorted, strictly increasing stamps; see
            :func:`kls_fusion.estimation.inertial.preprocess.prepare_imu`).
        epochs: :class:`~kls_fusion.estimation.inertial.preprocess.GnssEpochs` in the map frame of
            ``local_frame`` (only ``keep`` epochs with weight > 0 are used).
        frame_angles: encoder angles of the head, or None (only used for the reported base heading).
        cfg: configuration (imu.*, extrinsics.l_gnss*, solver.kf_*).
        local_frame: the map :class:`~kls_fusion.geometry.local_frame.LocalFrame` (its ``origin_lla``).
        standstill: the run's standstill intervals: with ``standstill.enabled`` every filter node inside
            one gets a zero-velocity update of the base (1-sigma ``standstill.zupt_sigma``) and, with the
            encoder, a zero-rate update: the gyro less the head's rate (fitted to the gyro at the
            standstills, :func:`~kls_fusion.estimation.inertial.standstill.base_rate_at_nodes`) is the bias.

    Raises:
        DataError: no usable GNSS epoch within the IMU span, too few IMU samples, bad stamps.
    """
    clock = time.perf_counter()
    origin = np.asarray(local_frame.origin_lla, dtype=float)
    model = _model(cfg, origin)
    inp, stats = _prepare_inputs(imu, epochs, cfg)
    if standstill is not None and cfg.standstill.enabled and standstill.intervals:
        zupt = standstill.covering(imu.t_ns[inp.nodes])
        zaru = None if frame_angles is None else base_rate_at_nodes(imu, frame_angles, standstill, inp.nodes, cfg)
        inp = dataclasses.replace(inp, zupt=zupt, l_base_imu=np.asarray(cfg.extrinsics.l_base_imu, dtype=float),
                                  zupt_var=float(cfg.standstill.zupt_sigma) ** 2,
                                  zaru=None if zaru is None else zaru[0], zaru_var=None if zaru is None else zaru[1])
        stats["zupt_nodes"] = int(np.count_nonzero(zupt))
        stats["zaru"] = zaru is not None
    K = inp.nodes.shape[0]

    bank, yaws, info, t_align_end = _align(inp, model, cfg)
    best, margin = 0, float("inf")
    if bank.size > 1:
        exclusion = max(2.5 * 2.0 * np.pi / bank.size, np.radians(30.0))
        window = t_align_end - float(inp.t[inp.nodes[0]])
        scores, n_scored, pruned_at, used, learned = _run_bank(
            bank, inp, model, yaws, t_align_end, t_align_end + (MAX_WINDOW_FACTOR - 1.0) * window, exclusion
        )
        best, margin = al.select_hypothesis(yaws, scores, exclusion)
        info["scores"] = [float(s) for s in scores]
        info["pruned_at_s"] = [None if np.isnan(x) else float(x) for x in pruned_at]
        info["epochs_scored"] = int(n_scored)
        info["window_used_s"] = float(used)
        if margin < AMBIGUOUS_MARGIN:
            warnings.warn(
                KalmanWarning(
                    f"heading alignment is ambiguous (likelihood margin {margin:.1f} over "
                    f"{n_scored} epochs, {used:.0f} s); the data may lack motion: consider a longer "
                    "solver.kalman.alignment_window_s"
                ),
                stacklevel=2,
            )
    info["chosen"] = int(best)
    info["margin"] = float(margin)
    info["yaw_deg"] = float(np.degrees(yaws[best]))
    t_bank = time.perf_counter() - clock

    main = bank.select(best)
    if bank.size > 1 and np.all(np.isfinite(learned[best])):
        # the noise factors learned by the chosen hypothesis over the alignment window
        main.ad.q[:], main.ad.lam[:] = learned[best]
    info["noise_factors_from_alignment"] = [float(main.ad.q[0]), float(main.ad.lam[0])]
    store = _Store(inp.t.shape[0], K, model.layout.n)
    rec = _forward(main, inp, model, k_end=K - 1, store=store)
    t_forward = time.perf_counter() - clock - t_bank
    sm = _smooth(store, inp, model)
    t_smooth = time.perf_counter() - clock - t_bank - t_forward

    return _result(imu, inp, model, cfg, store, sm, main, rec, info, stats, frame_angles,
                   {"alignment_s": t_bank, "forward_s": t_forward, "smoother_s": t_smooth})


def _run_bank(
    bank: _Bank, inp: _Inputs, model: _Model, yaws: np.ndarray, t_end: float, t_end_max: float, exclusion: float
) -> tuple[np.ndarray, int, np.ndarray, float, np.ndarray]:
    """Score every hypothesis over the alignment window, pruning hopeless ones on the way.

    Every PRUNE_CHECK_S the hypotheses whose score exceeds the best by more than PRUNE_SCORE
    (a likelihood ratio of e^-500) stop; their scores stay at that value (lower bounds of
    what they would reach), so the reported margin can only be an underestimate.  The bank
    runs at least to ``t_end``; if the margin is still below DECISIVE_MARGIN there (e.g. a
    standstill with a fixed head: no heading information yet) it goes on, up to ``t_end_max``.
    Returns (scores (H,), epochs scored, pruning time s since the start or NaN, window used s,
    the adaptive noise factors (H, 2) (q, lam) of each hypothesis where it stopped).
    """
    H = bank.size
    K = inp.nodes.shape[0]
    scores = np.zeros(H)
    pruned_at = np.full(H, np.nan)
    learned = np.full((H, 2), np.nan)  # adaptive noise factors (q, lam) of each hypothesis
    alive = np.arange(H)
    work = bank.select(alive)
    t_nodes = inp.t[inp.nodes]
    k, first, n_scored = 0, True, 0
    while True:
        k_next = int(min(K - 1, max(np.searchsorted(t_nodes, t_nodes[k] + PRUNE_CHECK_S), k + 1)))
        k_end = int(np.searchsorted(t_nodes, t_end, side="right")) - 1
        if k < k_end < k_next:
            k_next = k_end  # stop exactly at the end of the nominal window
        rec = _forward(work, inp, model, k_start=k, k_end=k_next, update_first=first, score_until=np.inf)
        scores[alive] += rec["score"]
        learned[alive, 0], learned[alive, 1] = work.ad.q, work.ad.lam
        n_scored += rec["n_scored"]
        first, k = False, k_next
        t_now = float(t_nodes[k])
        if k >= K - 1:
            break
        if t_now >= t_end - 1e-9:
            _, margin = al.select_hypothesis(yaws, scores, exclusion)
            if margin >= DECISIVE_MARGIN or t_now >= t_end_max:
                break
        keep = scores[alive] <= scores[alive].min() + PRUNE_SCORE
        if not np.all(keep):
            pruned_at[alive[~keep]] = t_now - t_nodes[0]
            alive = alive[keep]
            work = work.select(keep)
    return scores, n_scored, pruned_at, t_now - float(t_nodes[0]), learned


def _result(
    imu: ImuSamples,
    inp: _Inputs,
    model: _Model,
    cfg: Config,
    store: _Store,
    sm: _Smoothed,
    final: _Bank,
    rec: dict[str, Any],
    info: dict[str, Any],
    stats: dict[str, Any],
    frame_angles: FrameAngles | None,
    timing: dict[str, float],
) -> KalmanResult:
    L = model.layout
    j0 = int(inp.nodes[0])
    idx = np.arange(j0, inp.t.shape[0])
    cut = slice(j0, None)  # views, no copies of the per-sample arrays
    dx = sm.dx[cut]
    R_f, v_f, p_f = store.R[cut], store.v[cut], store.p[cut]
    R_s = so3.exp(dx[:, 6:9]) @ R_f
    p_s = p_f + dx[:, 0:3]
    v_s = v_f + dx[:, 3:6]
    gb = sm.bias[cut, 0:3] + dx[:, 9:12]
    ab = sm.bias[cut, 3:6] + dx[:, 12:15]
    cov6 = sm.cov6[cut]
    sig_p = np.sqrt(np.maximum(np.diagonal(cov6, axis1=1, axis2=2)[:, 0:3], 0.0))
    sig_a = np.sqrt(np.maximum(np.diagonal(cov6, axis1=1, axis2=2)[:, 3:6], 0.0))
    sig_v = np.sqrt(np.maximum(sm.var_v[cut], 0.0))
    t_ns = imu.t_ns[cut] - inp.delay_ns
    poses = PoseSamples(t_ns=t_ns, p=p_s, q=so3.matrix_to_quat(R_s), cov=cov6)
    forward = PoseSamples(t_ns=t_ns.copy(), p=p_f, q=so3.matrix_to_quat(R_f))

    Pf = final.P[0]
    lever = final.lg[0].copy()
    sig_lever = np.sqrt(np.diagonal(Pf)[L.lg]) if L.lg is not None else None
    if L.sg is not None and L.sa is not None:
        gs, as_ = final.sg[0].copy(), final.sa[0].copy()
        sig_gs, sig_as = np.sqrt(np.diagonal(Pf)[L.sg]), np.sqrt(np.diagonal(Pf)[L.sa])
    else:
        gs = as_ = sig_gs = sig_as = None

    # innovation statistics of the forward filter, robust and adaptive figures, agreement with GNSS
    stats = dict(stats)
    stats.update(_filter_stats(inp, model, rec, store, sm, final, R_s, p_s, v_s, gb, j0))
    stats.update({"first_imu_index": j0, "samples": int(idx.shape[0]), "states": int(L.n), "timing_s": timing})
    _, _, yaw_s = so3.matrix_to_euler_zyx(R_s[0])
    info = dict(info)
    info["yaw_smoothed_deg"] = float(np.degrees(yaw_s))
    r_s, p_s0, _ = so3.matrix_to_euler_zyx(R_s[0])
    info["roll_smoothed_deg"], info["pitch_smoothed_deg"] = float(np.degrees(r_s)), float(np.degrees(p_s0))
    if frame_angles is not None and len(frame_angles) > 1:
        ta = (frame_angles.t_ns - inp.t_ref_ns).astype(np.float64) * 1e-9
        ang = np.interp(inp.t[j0], ta, np.unwrap(frame_angles.angle))
        R_base_imu = head_model(cfg.extrinsics).R_base_imu(np.array([ang]))[0]  # tilt, encoder zero and sense
        info["base_yaw_smoothed_deg"] = float(np.degrees(al.yaw_of(R_s[0] @ R_base_imu.T)))
    return KalmanResult(
        poses=poses,
        velocity=v_s,
        gyro_bias=gb,
        accel_bias=ab,
        sigma_position=sig_p,
        sigma_velocity=sig_v,
        sigma_attitude=sig_a,
        lever_arm=lever,
        sigma_lever_arm=sig_lever,
        gyro_scale=gs,
        sigma_gyro_scale=sig_gs,
        accel_scale=as_,
        sigma_accel_scale=sig_as,
        forward=forward,
        imu_index=idx,
        alignment=info,
        stats=stats,
    )


def _filter_stats(inp: _Inputs, model: _Model, rec: dict[str, Any], store: _Store, sm: _Smoothed, final: _Bank,
                  R_s: np.ndarray, p_s: np.ndarray, v_s: np.ndarray, gb: np.ndarray, j0: int) -> dict[str, Any]:
    """Epoch counts, NIS statistics, adaptive factors, events, the smoothed trajectory's agreement
    with the fixes and the quality checks (module docstring, "Quality checks")."""
    E = inp.t_g.shape[0]
    w = rec["weight"]
    seen = rec["seen"]
    full = seen & (w >= 1.0)
    down = seen & (w < 1.0)
    used = seen & (w >= USED_WEIGHT)
    nis, nis0 = rec["nis"], rec["nis0"]
    ev = rec["event"]
    n_reset = int(np.count_nonzero(ev == EV_RESET))
    n_offset = int(np.count_nonzero(ev == EV_OFFSET))
    n_infl = int(np.count_nonzero(ev == EV_INFLATED))
    fin0 = seen & np.isfinite(nis0)

    # smoothed antenna at the epochs against the fixes, normalized by the reported sigma
    node = np.where(seen, rec["node"], 0)
    j = inp.nodes[node] - j0
    tau = rec["tau"]
    lg = final.lg[0]
    omega = inp.gyro[j + j0] - gb[j]
    Rg = R_s[j] @ so3.exp(omega * tau[:, None])
    h_s = p_s[j] + v_s[j] * tau[:, None] + np.einsum("eij,j->ei", Rg, lg)
    r = inp.z - h_s
    sig = np.sqrt(np.maximum(np.diagonal(inp.Rm, axis1=1, axis2=2), 1e-300))
    zr = r / sig
    z2 = np.einsum("ei,eij,ej->e", r, np.linalg.inv(inp.Rm), r) / 3.0

    def rms(mask: np.ndarray) -> float:
        return float(np.sqrt(np.mean(z2[mask]))) if np.any(mask) else float("nan")

    agree_used = rms(used)
    far = float(np.count_nonzero(seen & (z2 > FAR_SIGMA**2))) / max(int(np.count_nonzero(seen)), 1)
    n_seen = max(int(np.count_nonzero(seen)), 1)
    frac_down = float(np.count_nonzero(w[seen] < USED_WEIGHT)) / n_seen
    q_fin, lam_fin = float(final.ad.q[0]), float(final.ad.lam[0])
    q_run = rec["q"][seen] if np.any(seen) else np.ones(1)
    lam_run = rec["lam"][seen] if np.any(seen) else np.ones(1)

    def t_ns(e: int) -> int:
        return int(np.round(inp.t_g[e] * 1e9)) + inp.t_ref_ns

    down_idx = np.flatnonzero(down)
    events = [dict(ev_, t_ns=t_ns(int(ev_["epoch"])), epoch=int(inp.epoch_id[int(ev_["epoch"])]))
              for ev_ in rec.get("events", [])[:200]]
    for ev_ in events:
        ev_.pop("t", None)
    checks = _checks(agree_used, far, frac_down, n_reset, n_offset, q_fin, float(np.max(q_run)), lam_fin,
                     int(np.count_nonzero(used)))
    return {
        "epochs_updated": int(np.count_nonzero(full)),
        "epochs_used": int(np.count_nonzero(used)),
        "epochs_downweighted": int(down_idx.size),
        "epochs_rejected": int(down_idx.size),
        "epochs_forced": n_offset,
        "epochs_inflated": n_infl,
        "resets": n_reset,
        "offsets_accepted": n_offset,
        "rejected": [{"t_ns": t_ns(int(e)), "epoch": int(inp.epoch_id[e]), "nis": float(nis0[e]),
                      "weight": float(w[e])} for e in down_idx[:200]],
        "events": events,
        "gate_chi2": model.gate,
        "nis_mean": float(np.mean(nis[full])) if np.any(full) else float("nan"),
        "nis_median": float(np.median(nis0[fin0])) if np.any(fin0) else float("nan"),
        "nis_p95": float(np.percentile(nis0[fin0], 95)) if np.any(fin0) else float("nan"),
        "nis_final_median": float(np.median(nis[seen])) if np.any(seen) else float("nan"),
        "innovation_rms_enu": [float(x) for x in np.sqrt(np.nanmean(rec["nu"][full] ** 2, axis=0))]
        if np.any(full) else [float("nan")] * 3,
        "adaptive": {
            "process_noise_factor": q_fin,  # on the IMU white-noise PSD; sqrt: on the densities
            "process_noise_factor_max": float(np.max(q_run)),
            "noise_density_factor": float(np.sqrt(q_fin)),
            "gnss_covariance_factor": lam_fin,
            "gnss_covariance_factor_range": [float(np.min(lam_run)), float(np.max(lam_run))],
            "process_noise_inflation_max": float(np.max(rec["alpha"])) if E else 1.0,
            "bounds": {"process_noise_factor": [1.0, Q_MAX], "gnss_covariance_factor": [R_MIN, R_MAX]},
        },
        "gnss_agreement": {
            "normalized_rms_used": agree_used,
            "normalized_rms_all": rms(seen),
            "fraction_beyond_5_sigma": far,  # of all fixes, sqrt(r^T R^-1 r / 3) > FAR_SIGMA
            "normalized_rms_enu_used": [float(x) for x in np.sqrt(np.mean(zr[used] ** 2, axis=0))]
            if np.any(used) else [float("nan")] * 3,
            "rms_enu_m_used": [float(x) for x in np.sqrt(np.mean(r[used] ** 2, axis=0))]
            if np.any(used) else [float("nan")] * 3,
            "epochs": int(np.count_nonzero(used)),
        },
        "checks": [c.to_dict() for c in checks],
    }


def _checks(agree: float, far: float, frac_down: float, n_reset: int, n_offset: int, q_fin: float, q_max: float,
            lam: float, n_used: int) -> list[Check]:
    """The step's quality checks (thresholds: module docstring)."""
    out = []
    if n_used == 0:
        out.append(Check("kalman.gnss_agreement", FAIL, "no GNSS fix was used at a weight of 0.5 or more"))
    else:
        out.append(graded("kalman.gnss_agreement", agree, AGREE_WARN, AGREE_FAIL,
                          "RMS of (smoothed antenna - used GNSS fix) over the fixes' reported sigma"))
    out.append(graded("kalman.gnss_disagreement", far, FAR_WARN, FAR_FAIL,
                      f"fraction of all GNSS fixes more than {FAR_SIGMA:g} sigma from the smoothed antenna"))
    out.append(graded("kalman.downweighted_fraction", frac_down, DOWN_WARN, DOWN_FAIL,
                      "fraction of GNSS fixes down-weighted below 0.5"))
    n_ev = n_reset + n_offset
    if n_ev:
        out.append(Check("kalman.resets", WARN,
                         f"{n_reset} re-initialisation(s) from GNSS (the filter disagreed with the fixes in position "
                         f"and velocity) and {n_offset} accepted position offset(s) of the fixes", n_ev, 0))
    else:
        out.append(Check("kalman.resets", PASS, "no re-initialisation, no accepted offset of the fixes", 0, 0))
    at_bound = q_max >= Q_MAX * 0.999 or lam >= R_MAX * 0.999
    if at_bound:
        out.append(Check("kalman.noise_adaptation", WARN,
                         f"adaptive noise at its bound: IMU noise PSD x {q_max:.3g} (bound {Q_MAX:.3g}), GNSS "
                         f"covariance x {lam:.3g} (bound {R_MAX:.3g}); the configured noise is far from the data's",
                         q_max, Q_MAX))
    else:
        out.append(Check("kalman.noise_adaptation", PASS,
                         f"IMU noise PSD x {q_fin:.3g} (max {q_max:.3g}), GNSS covariance x {lam:.3g}", q_max, Q_MAX))
    return out
