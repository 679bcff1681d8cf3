"""Loosely coupled GNSS/INS error-state Kalman filter with a Rauch-Tung-Striebel smoother.

Step 1 of the workflow ("kalman"): an initial trajectory (pose of ``imu`` in ``map``), IMU
biases and the GNSS lever arm, from IMU and GNSS alone, with an automatic initial alignment.

Nominal state: ``R`` = R_map_imu, ``v``, ``p`` (map ENU), gyro/accel biases ``b_g, b_a``
(imu axes), optionally diagonal scale factors ``s_g, s_a`` and the lever arm ``l_g`` (imu axes).
It is integrated at IMU rate by :mod:`kls_fusion.estimation.strapdown` with the IMU model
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

Robustness: the normalized innovation squared NIS = nu^T S^-1 nu is gated at
``solver.kf_gate_chi2`` (default 16.27 = chi-square 3 dof, 99.9 %); a rejected epoch is
reported.  After ``solver.kf_max_rejections`` consecutive rejections the next epoch is
"forced": the position covariance is inflated by nu nu^T (the filter admits that its
position, not the fix, is off) and the epoch is used; so a filter that drifted during an
outage, or a persistent jump of the fixes, cannot lock the filter out, and the jump is taken
up by the position rather than leaking into attitude and biases.  Joseph-form updates.

Prediction runs between "nodes": the IMU samples nearest to GNSS epochs, plus extra nodes so
that no interval exceeds ``solver.kf_max_interval_s`` (GNSS outages are bridged by prediction).
The nominal trajectory of an interval is integrated vectorized (biases are constant between
updates); only the covariance recursion loops over IMU samples.

Smoother (RTS, memory-conscious): the forward pass stores the nominal trajectory at every IMU
sample (prior between nodes, posterior at nodes) and, per node, the prior and posterior
covariance and the update correction.  The backward pass re-propagates each interval's
covariance from the stored nominal and applies, for every sample j of interval k,
``dx_j = P_j Phi(k+1, j)^T P_{k+1|k}^-1 dx_{k+1}`` and
``P^s_j = P_j + G_j (P^s_{k+1} - P_{k+1|k}) G_j^T`` (the composition of the one-step RTS gains
when no measurement lies in between), vectorized over the samples of the interval.
Memory: about 75 floats per IMU sample (nominal state, smoothed correction, 6x6 pose
covariance) + 2 N^2 per node: about 130 MB for 7 min at 400 Hz with 7 Hz GNSS and N = 24.

Initial alignment (no heading needed): :mod:`kls_fusion.estimation.alignment` gives roll/pitch
(static start: averaged gyro-compensated accelerometer; otherwise the closed-form in-motion
match of the double-integrated IMU to the GNSS track) and a coarse heading.  A bank of
``solver.kf_heading_hypotheses`` filters with headings spread evenly over the circle (the
first at the coarse heading) runs, vectorized, over the first ``solver.kf_alignment_window_s``
(longer, up to 4 windows, while the likelihood margin is not decisive, e.g. during a
standstill with a fixed head) and is scored by the GNSS innovation likelihood; hopeless
hypotheses are pruned on the way; the main filter restarts from the best hypothesis'
initial state.  Frame angles (encoder) are optional; they only give the reported
base heading.

Time: the IMU physical sample time is the stamp minus imu.delay_s; GNSS stamps are taken as
exact.  Inside, float64 seconds relative to the first IMU sample's physical time.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import DataError
from kls_fusion.estimation import alignment as al
from kls_fusion.estimation.bias_model import bias_process_density
from kls_fusion.estimation.strapdown import correct_imu, gravity_gradient, propagate
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import earth_rate_enu, gravity_enu
from msg_adapters.containers import FrameAngles, ImuSamples, PoseSamples

if TYPE_CHECKING:
    from kls_fusion.estimation.preprocess import GnssEpochs
    from kls_fusion.io.geodesy import LocalFrame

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
    alignment: heading hypotheses and scores, chosen heading, method; stats: innovation
    statistics, rejected epochs, gaps, timings.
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
    Q1: np.ndarray  # discrete noise Qd(dt) = Q1 dt + Q2 dt^2 + Q3 dt^3
    Q2: np.ndarray
    Q3: np.ndarray
    gate: float
    max_rejections: int

    def qd(self, dt: np.ndarray) -> np.ndarray:
        """Discrete process noise (m, N, N) of steps dt (m,); (N, N) when the steps are equal."""
        if dt.shape[0] and np.ptp(dt) <= 1e-9 * dt[0]:
            d = float(dt.mean())
            return self.Q1 * d + self.Q2 * d * d + self.Q3 * d * d * d
        d = dt[:, None, None]
        return self.Q1 * d + self.Q2 * d * d + self.Q3 * d * d * d


def _model(cfg: Config, origin_lla: np.ndarray) -> _Model:
    layout = StateLayout.build(estimate_scale=cfg.imu.estimate_scale, estimate_lever_arm=cfg.extrinsics.estimate_l_gnss)
    w_ie = earth_rate_enu(np.radians(origin_lla[0]))
    imu = cfg.imu
    q_a, q_g = imu.accel_noise_density**2, imu.gyro_noise_density**2
    q_bg = bias_process_density(imu.gyro_bias_random_walk, imu.gyro_bias_instability) ** 2
    q_ba = bias_process_density(imu.accel_bias_random_walk, imu.accel_bias_instability) ** 2
    N = layout.n
    I3 = np.eye(3)
    Q1, Q2, Q3 = np.zeros((N, N)), np.zeros((N, N)), np.zeros((N, N))
    Q1[layout.v, layout.v] = q_a * I3
    Q1[layout.th, layout.th] = q_g * I3
    Q1[layout.bg, layout.bg] = q_bg * I3
    Q1[layout.ba, layout.ba] = q_ba * I3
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
        gate=float(cfg.solver.kf_gate_chi2),
        max_rejections=int(cfg.solver.kf_max_rejections),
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


def _propagate_covariance(P: np.ndarray, Phi: np.ndarray, Qd: np.ndarray) -> np.ndarray:
    """P (H, N, N) through the steps Phi (H, m, N, N) with noise Qd ((m,) N, N): the IMU-rate loop."""
    m = Phi.shape[1]
    Qs = [Qd] * m if Qd.ndim == 2 else Qd
    if P.shape[0] == 1:  # the main filter: 2-D products are faster
        P2, F2 = P[0], Phi[0]
        for j in range(m):
            Fj = F2[j]
            P2 = Fj @ P2 @ Fj.T + Qs[j]
        return P2[None]
    for j in range(m):
        Fj = Phi[:, j]
        P = Fj @ P @ np.swapaxes(Fj, -1, -2) + Qs[j]
    return P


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
    max_int = max(float(cfg.solver.kf_max_interval_s), 2.0 * dt_nom)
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
    """H filters in parallel: nominal states (H, ...) and covariances (H, N, N)."""

    def __init__(self, R: np.ndarray, v: np.ndarray, p: np.ndarray, bg: np.ndarray, ba: np.ndarray,
                 sg: np.ndarray, sa: np.ndarray, lg: np.ndarray, P: np.ndarray) -> None:
        self.R, self.v, self.p = R.copy(), v.copy(), p.copy()
        self.bg, self.ba, self.sg, self.sa, self.lg = bg.copy(), ba.copy(), sg.copy(), sa.copy(), lg.copy()
        self.P = P.copy()
        self.n_rej = np.zeros(R.shape[0], dtype=int)

    @property
    def size(self) -> int:
        return int(self.R.shape[0])

    def select(self, index: Any) -> _Bank:
        """The filters ``index`` (int, mask or index array) as a new bank (copies)."""
        s = slice(index, index + 1) if isinstance(index, (int, np.integer)) else index
        b = _Bank(self.R[s], self.v[s], self.p[s], self.bg[s], self.ba[s], self.sg[s], self.sa[s], self.lg[s], self.P[s])
        b.n_rej = self.n_rej[s].copy()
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


@dataclass(eq=False)
class _UpdateOut:
    nis: np.ndarray
    logdet: np.ndarray
    accepted: np.ndarray
    forced: np.ndarray
    nu: np.ndarray
    S: np.ndarray
    dx: np.ndarray
    inflation: np.ndarray  # (H, 3, 3) added to the position covariance of forced epochs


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


def _update(bank: _Bank, model: _Model, omega_j: np.ndarray, tau: float, z: np.ndarray, Rm: np.ndarray) -> _UpdateOut:
    """One GNSS epoch (antenna position z (3,), covariance Rm (3, 3)) for every filter of the bank."""
    L = model.layout
    N = L.n
    h, Hm = _measurement(bank, model, omega_j, tau)
    nu = z[None, :] - h
    PHt = bank.P @ np.swapaxes(Hm, 1, 2)
    S = Hm @ PHt + Rm
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    Sinv = np.linalg.inv(S)
    nis = np.einsum("hi,hij,hj->h", nu, Sinv, nu)
    logdet = np.linalg.slogdet(S)[1]
    accepted = nis <= model.gate
    forced = ~accepted & (bank.n_rej >= model.max_rejections)
    inflation = np.zeros((bank.size, 3, 3))
    if np.any(forced):
        # the filter admits its position is off: position covariance += nu nu^T, then a normal update
        inflation[forced] = np.einsum("hi,hj->hij", nu[forced], nu[forced])
        P = bank.P.copy()
        P[:, L.p, L.p] += inflation
        bank.P = P
        PHt = bank.P @ np.swapaxes(Hm, 1, 2)
        S = Hm @ PHt + Rm
        S = 0.5 * (S + np.swapaxes(S, 1, 2))
        Sinv = np.linalg.inv(S)
    use = accepted | forced
    K = PHt @ Sinv
    K[~use] = 0.0
    dx = np.einsum("hni,hi->hn", K, nu)
    IKH = np.eye(N) - K @ Hm
    P = IKH @ bank.P @ np.swapaxes(IKH, 1, 2) + K @ Rm @ np.swapaxes(K, 1, 2)
    bank.P = 0.5 * (P + np.swapaxes(P, 1, 2))
    bank.n_rej = np.where(use, 0, bank.n_rej + 1)
    bank.apply(dx, L)
    return _UpdateOut(nis, logdet, accepted, forced, nu, S, dx, inflation)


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

    Returns the score increments (H,) of the epochs up to ``score_until`` and, for H = 1,
    per-epoch records (NIS, acceptance, innovations).
    """
    H = bank.size
    E = inp.t_g.shape[0]
    rec = {
        "score": np.zeros(H),
        "n_scored": 0,
        "nis": np.full(E, np.nan),
        "accepted": np.zeros(E, dtype=bool),
        "forced": np.zeros(E, dtype=bool),
        "nu": np.full((E, 3), np.nan),
        "S_diag": np.full((E, 3), np.nan),
    }
    t, nodes = inp.t, inp.nodes
    for k in range(k_start, k_end + 1):
        j = int(nodes[k])
        delta = np.zeros((H, model.layout.n))
        first_epoch = int(inp.node_first[k]) if (k > k_start or update_first) else int(inp.node_first[k + 1])
        for e in range(first_epoch, int(inp.node_first[k + 1])):
            omega_j, _ = correct_imu(inp.gyro[j][None, None], inp.accel[j][None, None], bank.bg, bank.ba, bank.sg, bank.sa)
            out = _update(bank, model, omega_j[:, 0], float(inp.t_g[e] - t[j]), inp.z[e], inp.Rm[e])
            delta += out.dx
            if store is not None and out.forced[0]:
                # process noise injected before this node: the smoother must see it in the prior
                store.P_prior[k][model.layout.p, model.layout.p] += out.inflation[0]
            if inp.t_g[e] <= score_until:
                rec["score"] += al.hypothesis_score(out.nis, out.logdet)
                rec["n_scored"] += 1
            if H == 1:
                rec["nis"][e] = out.nis[0]
                rec["accepted"][e] = out.accepted[0]
                rec["forced"][e] = out.forced[0]
                rec["nu"][e] = out.nu[0]
                rec["S_diag"][e] = np.diagonal(out.S[0])
        if store is not None:
            store.R[j], store.v[j], store.p[j] = bank.R[0], bank.v[0], bank.p[0]
            store.node_bias[k] = np.concatenate([bank.bg[0], bank.ba[0], bank.sg[0], bank.sa[0], bank.lg[0]])
            store.P_post[k] = bank.P[0]
            store.delta[k] = delta[0]
        if k == k_end:
            break
        j1 = int(nodes[k + 1])
        sl = slice(j, j1 + 1)
        omega, f = correct_imu(inp.gyro[sl], inp.accel[sl], bank.bg, bank.ba, bank.sg, bank.sa)
        tr = propagate(bank.R, bank.v, bank.p, t[sl], omega, f, model.origin_lla, model.w_ie)
        dt = np.diff(t[sl])
        Phi = _transitions(tr.R_map_imu, tr.f_map, omega, f, dt, bank.sg, bank.sa, model)
        bank.P = _propagate_covariance(bank.P, Phi, model.qd(dt))
        bank.R, bank.v, bank.p = tr.R_map_imu[:, -1], tr.v_map[:, -1], tr.p_map[:, -1]
        if store is not None:
            store.R[j + 1 : j1 + 1] = tr.R_map_imu[0, 1:]
            store.v[j + 1 : j1 + 1] = tr.v_map[0, 1:]
            store.p[j + 1 : j1 + 1] = tr.p_map[0, 1:]
            store.R_prior[k + 1] = tr.R_map_imu[0, -1]
            store.P_prior[k + 1] = bank.P[0]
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
        Qd = model.qd(dt)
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
    d[L.ba] = cfg.imu.accel_turn_on_bias_sigma**2
    if L.sg is not None and L.sa is not None:
        d[L.sg] = (cfg.imu.gyro_scale_sigma_ppm * 1e-6) ** 2
        d[L.sa] = (cfg.imu.accel_scale_sigma_ppm * 1e-6) ** 2
    if L.lg is not None:
        d[L.lg] = cfg.extrinsics.l_gnss_sigma**2
    return np.diag(d)


def _align(inp: _Inputs, model: _Model, cfg: Config) -> tuple[_Bank, np.ndarray, dict[str, Any], float]:
    """Coarse alignment and the bank of heading hypotheses (not yet run); returns (bank, yaws, info, t_end)."""
    t = inp.t
    j0 = int(inp.nodes[0])
    t0 = float(t[j0])
    l_g = np.asarray(cfg.extrinsics.l_gnss, dtype=float)
    H = max(int(cfg.solver.kf_heading_hypotheses), 1)
    window = float(cfg.solver.kf_alignment_window_s)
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
        tau, c, g_norm, accel_std=cfg.solver.kf_static_accel_std, min_duration_s=1.0,
        antenna_t=tau_g, antenna_enu=enu, lever_h=lever_h,
    )
    sig_bg = np.full(3, cfg.imu.gyro_turn_on_bias_sigma)
    bg0 = np.zeros(3)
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
            bg0 = g_rate.mean(axis=0) - w_up
            sig_bg = np.sqrt(np.std(g_rate, axis=0) ** 2 / n_static + model.w_ie[1] ** 2 + (1e-6) ** 2)
            sig_bg = np.minimum(sig_bg, cfg.imu.gyro_turn_on_bias_sigma)
        sig_tilt = max(cfg.imu.accel_turn_on_bias_sigma / g_norm, np.radians(0.1))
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
    bank = _Bank(R_h, v_h, p_h, np.broadcast_to(bg0, (H, 3)), z3, z3, z3,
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
        "gyro_bias_from_static": bool(np.any(bg0 != 0.0)),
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
) -> KalmanResult:
    """GNSS/INS filter + RTS smoother with automatic alignment (module docstring).

    Args:
        imu: prepared IMU samples (sorted, strictly increasing stamps; see
            :func:`kls_fusion.estimation.preprocess.prepare_imu`).
        epochs: :class:`~kls_fusion.estimation.preprocess.GnssEpochs` in the map frame of
            ``local_frame`` (only ``keep`` epochs with weight > 0 are used).
        frame_angles: encoder angles of the head, or None (only used for the reported base heading).
        cfg: configuration (imu.*, extrinsics.l_gnss*, solver.kf_*).
        local_frame: the map :class:`~kls_fusion.io.geodesy.LocalFrame` (its ``origin_lla``).

    Raises:
        DataError: no usable GNSS epoch within the IMU span, too few IMU samples, bad stamps.
    """
    clock = time.perf_counter()
    origin = np.asarray(local_frame.origin_lla, dtype=float)
    model = _model(cfg, origin)
    inp, stats = _prepare_inputs(imu, epochs, cfg)
    K = inp.nodes.shape[0]

    bank, yaws, info, t_align_end = _align(inp, model, cfg)
    best, margin = 0, float("inf")
    if bank.size > 1:
        exclusion = max(2.5 * 2.0 * np.pi / bank.size, np.radians(30.0))
        window = t_align_end - float(inp.t[inp.nodes[0]])
        scores, n_scored, pruned_at, used = _run_bank(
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
                    "solver.kf_alignment_window_s"
                ),
                stacklevel=2,
            )
    info["chosen"] = int(best)
    info["margin"] = float(margin)
    info["yaw_deg"] = float(np.degrees(yaws[best]))
    t_bank = time.perf_counter() - clock

    main = bank.select(best)
    store = _Store(inp.t.shape[0], K, model.layout.n)
    rec = _forward(main, inp, model, k_end=K - 1, store=store)
    t_forward = time.perf_counter() - clock - t_bank
    sm = _smooth(store, inp, model)
    t_smooth = time.perf_counter() - clock - t_bank - t_forward

    return _result(imu, inp, model, cfg, store, sm, main, rec, info, stats, frame_angles,
                   {"alignment_s": t_bank, "forward_s": t_forward, "smoother_s": t_smooth})


def _run_bank(
    bank: _Bank, inp: _Inputs, model: _Model, yaws: np.ndarray, t_end: float, t_end_max: float, exclusion: float
) -> tuple[np.ndarray, int, np.ndarray, float]:
    """Score every hypothesis over the alignment window, pruning hopeless ones on the way.

    Every PRUNE_CHECK_S the hypotheses whose score exceeds the best by more than PRUNE_SCORE
    (a likelihood ratio of e^-500) stop; their scores stay at that value (lower bounds of
    what they would reach), so the reported margin can only be an underestimate.  The bank
    runs at least to ``t_end``; if the margin is still below DECISIVE_MARGIN there (e.g. a
    standstill with a fixed head: no heading information yet) it goes on, up to ``t_end_max``.
    Returns (scores (H,), epochs scored, pruning time s since the start or NaN, window used s).
    """
    H = bank.size
    K = inp.nodes.shape[0]
    scores = np.zeros(H)
    pruned_at = np.full(H, np.nan)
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
    return scores, n_scored, pruned_at, t_now - float(t_nodes[0])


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

    # innovation statistics of the forward filter
    nis = rec["nis"]
    acc, forced = rec["accepted"], rec["forced"]
    used = acc | forced
    rejected = np.flatnonzero(~used & np.isfinite(nis))
    rej_list = [
        {"t_ns": int(inp.t_g[e] * 1e9) + inp.t_ref_ns, "epoch": int(inp.epoch_id[e]), "nis": float(nis[e])}
        for e in rejected[:200]
    ]
    finite = np.isfinite(nis)
    stats = dict(stats)
    stats.update(
        {
            "epochs_updated": int(np.count_nonzero(used)),
            "epochs_rejected": int(rejected.size),
            "epochs_forced": int(np.count_nonzero(forced)),
            "rejected": rej_list,
            "gate_chi2": model.gate,
            "nis_mean": float(np.mean(nis[acc])) if np.any(acc) else float("nan"),
            "nis_median": float(np.median(nis[finite])) if np.any(finite) else float("nan"),
            "nis_p95": float(np.percentile(nis[finite], 95)) if np.any(finite) else float("nan"),
            "innovation_rms_enu": [float(x) for x in np.sqrt(np.nanmean(rec["nu"][acc] ** 2, axis=0))]
            if np.any(acc) else [float("nan")] * 3,
            "first_imu_index": j0,
            "samples": int(idx.shape[0]),
            "states": int(L.n),
            "timing_s": timing,
        }
    )
    _, _, yaw_s = so3.matrix_to_euler_zyx(R_s[0])
    info = dict(info)
    info["yaw_smoothed_deg"] = float(np.degrees(yaw_s))
    r_s, p_s0, _ = so3.matrix_to_euler_zyx(R_s[0])
    info["roll_smoothed_deg"], info["pitch_smoothed_deg"] = float(np.degrees(r_s)), float(np.degrees(p_s0))
    if frame_angles is not None and len(frame_angles) > 1:
        ta = (frame_angles.t_ns - inp.t_ref_ns).astype(np.float64) * 1e-9
        ang = np.interp(inp.t[j0], ta, np.unwrap(frame_angles.angle))
        R_base_imu = so3.euler_zyx_to_matrix(0.0, 0.0, ang + np.radians(cfg.extrinsics.encoder_offset_deg))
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
