"""The initial alignment window: GNSS epochs and the IMU between them until the fit holds.

Model (docs/live_engine.md, "Initialisation from any heading"): every accepted GNSS epoch
extends the window; the IMU between epochs is preintegrated interval by interval without
gravity and composed (:meth:`AlignmentWindow._compose`), with first-order Jacobians of the
deltas w.r.t. theta = (accelerometer bias, gyro bias, gyro-z scale error).  From 4 epochs
over ``live.alignment.min_s`` the window is fitted every 0.5 s by
:func:`~kls_fusion.live.alignment.align_with_imu_errors` (the antenna track against the IMU,
theta with the configured turn-on and scale sigmas as priors, relinearized while theta
turns the window by more than 2 mrad).  Accepted when the variance factor is <= 25 and the
heading sigma, at the window's start and propagated to its end, is <= the limit
``live.alignment.max_heading_sigma_deg``; beyond ``live.alignment.max_s`` the older half is dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.estimation.calibration.priors import gyro_bias_prior
from kls_fusion.geometry.earth import gravity_enu
from kls_fusion.geometry.so3 import hat
from kls_fusion.live.alignment import AlignmentResult, align_with_imu_errors
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.gnss import GnssQueue
from kls_fusion.live.imu_buffer import NS, ImuBuffer, ImuNoise, combined_params

# a window epoch: (stamp ns physical, antenna ENU (3,) m, sigma m, cov (3, 3) m^2)
WindowEpoch = tuple[int, np.ndarray, float, np.ndarray]
# window deltas since its start and their theta Jacobians: (dR, dv, dp, A rotation right, V, P)
Deltas = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
# one interval: (dR, dv, dp, dt s, J_R, J_v, J_p), J (3, 7) w.r.t. theta
Interval = tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class InitialState:
    """The accepted fit as a smoother start at the window's first epoch ``t_ns``: pose
    (gtsam.Pose3 imu in map), v_map (3,) m/s, bias (gtsam ConstantBias), gyro-z scale error,
    cov (16, 16) (rot body, trans body, vel, bias, s) and the window's later ``epochs``."""

    t_ns: int
    pose: Any
    v_map: np.ndarray
    bias: Any
    scale: float
    cov: np.ndarray
    epochs: list[WindowEpoch]


def _identity_deltas() -> Deltas:
    z = np.zeros((3, 7))
    return np.eye(3), np.zeros(3), np.zeros(3), z, z, z


class AlignmentWindow:
    """The window's epochs, its composed deltas and the last fit's verdict (``status``, words)."""

    def __init__(self, gtsam: Any, cfg: Config, buffer: ImuBuffer, noise: ImuNoise, prior_sigmas: np.ndarray,
                 counters: EngineCounters) -> None:
        self._gtsam = gtsam
        self._live = cfg.live
        self._buffer = buffer
        self._counters = counters
        self.prior = prior_sigmas  # theta's 1-sigma: turn-on biases (6), gyro-z scale
        # theta's prior mean: the configured gyro bias (kls-fusion calibrate's imu.gyro.bias_prior)
        self.prior_mean = np.concatenate([np.zeros(3), gyro_bias_prior(cfg.imu.gyro)[0], [0.0]])
        # gravity-free, no Coriolis: predictions from the identity are the bias-corrected deltas
        self._prm = combined_params(gtsam, np.zeros(3), noise)
        self.pim: Any = None
        self.t = 0  # the end of the composed deltas (physical ns)
        self.epochs: list[WindowEpoch] = []
        self._snaps: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._acc: Deltas = _identity_deltas()
        self.theta = np.zeros(7)  # linearization point of the window's IMU errors
        self.last_try = 0
        self.no_imu = 0  # epochs older than the first IMU sample
        self.tried = False
        self.result: AlignmentResult | None = None
        self.status = "no GNSS fix yet"

    @property
    def active(self) -> bool:
        return self.pim is not None

    @property
    def deltas(self) -> Deltas:
        """(dR, dv, dp) of the IMU from the window's first epoch to its last (start frame,
        gravity-free, with theta removed) and their Jacobians (A rotation right, V, P) (3, 7)
        w.r.t. theta."""
        return self._acc

    def clear(self) -> None:
        """No window (the next epoch starts one)."""
        self.pim = None
        self.epochs, self._snaps = [], []

    def reset(self, status: str) -> None:
        """Forget the window and its linearization point (an engine reset)."""
        self.clear()
        self.theta = np.zeros(7)
        self.last_try = 0
        self.tried = False
        self.status = status

    def reason(self, rate: str) -> str:
        """Why no fit is accepted yet, in words with numbers; ``rate`` describes the GNSS rate."""
        if self.tried:
            return self.status
        n = len(self.epochs)
        span = (self.epochs[-1][0] - self.epochs[0][0]) / NS if n else 0.0
        extra = f"; {self.no_imu} fixes older than the first IMU sample" if self.no_imu else ""
        return (f"the alignment window holds {n} usable GNSS epochs over {span:.1f} s{rate} "
                f"(needs 4 and live.alignment.min_s {self._live.alignment.min_s:g} s{extra})")

    def _start(self, first: WindowEpoch) -> None:
        gtsam = self._gtsam
        self.pim = gtsam.PreintegratedCombinedMeasurements(self._prm, gtsam.imuBias.ConstantBias())
        self.t = first[0]
        self.epochs = [first]
        z = np.zeros((3, 7))
        self._snaps = [(np.zeros(3), np.eye(3), z, z)]
        self._acc = _identity_deltas()
        self._buffer.prune_before(first[0] + self._buffer.delay_ns)

    def advance(self, queue: GnssQueue, wm: int, origin_lla: np.ndarray, l_imu_gnss: np.ndarray) -> InitialState | None:
        """Take the queue's epochs up to the watermark wm (physical ns) into the window and fit
        it; the initial state once a fit is accepted (the window is then kept as it is)."""
        heap = queue.heap
        live = self._live
        while heap and heap[0][0] <= wm:
            t_g, _, enu, cov, _q = queue.pop()
            traw = self._buffer.view()[0]
            if traw.shape[0] == 0 or traw[0] - self._buffer.delay_ns > t_g:
                self.no_imu += 1
                continue  # no IMU before this epoch
            sigma = float(math.sqrt(max(np.trace(cov) / 3.0, 1e-8)))
            if self.pim is None:
                self._start((t_g, enu, sigma, cov))
                continue
            self._step(t_g)
            self.epochs.append((t_g, enu, sigma, cov))
            span = t_g - self.epochs[0][0]
            if span >= live.alignment.min_s * NS and len(self.epochs) >= 4 and t_g - self.last_try >= NS // 2:
                self.last_try = t_g
                init = self._try(origin_lla, l_imu_gnss)
                if init is not None:
                    return init
            if span > live.alignment.max_s * NS:
                self._slide()
        return None

    def _slide(self) -> None:
        """Drop the older half of the window and re-integrate from the new first epoch."""
        keep = self.epochs[len(self.epochs) // 2:]
        self._start(keep[0])
        for ep in keep[1:]:
            self._step(ep[0])
            self.epochs.append(ep)

    def _step(self, t_g: int) -> None:
        """Extend the preintegration to t_g and snapshot (dP, dR) since the window start, with
        their Jacobians w.r.t. theta.

        GTSAM's tangent-space preintegration degrades once the integrated rotation nears pi
        (measured: 15 deg error after 3 s of head rotation), so each epoch interval is
        preintegrated on its own and composed (:meth:`_compose`)."""
        th = self.theta
        self._acc = self._compose(self._acc, self._interval(self.t, t_g, th[0:6], self._inv_scale(th)))
        self.t = t_g
        R, v, p, A, V, P = self._acc
        self._snaps.append((p, R, P, A))

    def _interval(self, t_a: int, t_b: int, bias_hat: np.ndarray, inv_scale: np.ndarray) -> Interval:
        """Preintegrate [t_a, t_b] from scratch with the bias estimate ``bias_hat`` (6,) and
        gyro correction ``inv_scale``: (dR, dv, dp, dt, J_R, J_v, J_p), the J (3, 7) w.r.t.
        theta.  The bias Jacobians come from GTSAM's first-order bias correction (predictions
        with perturbed biases); a scale error s acts as a gyro-z bias s * (mean rate)."""
        gtsam = self._gtsam
        pim = self.pim
        b0 = np.asarray(bias_hat, dtype=float)
        pim.resetIntegrationAndSetBias(gtsam.imuBias.ConstantBias(b0[0:3], b0[3:6]))
        w_z = self._buffer.integrate(pim, t_a, t_b, inv_scale)
        dRi = pim.deltaRij().matrix()
        dvi, dpi = pim.deltaVij(), pim.deltaPij()
        nav0 = gtsam.NavState()
        JR, Jv, Jp = np.zeros((3, 7)), np.zeros((3, 7)), np.zeros((3, 7))
        for j, eps in enumerate((1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4)):
            b = b0.copy()
            b[j] += eps
            nav = pim.predict(nav0, gtsam.imuBias.ConstantBias(b[0:3], b[3:6]))
            JR[:, j] = gtsam.Rot3.Logmap(gtsam.Rot3(dRi.T @ nav.attitude().matrix())) / eps
            Jv[:, j] = (nav.velocity() - dvi) / eps
            Jp[:, j] = (nav.position() - dpi) / eps
        for J in (JR, Jv, Jp):
            J[:, 6] = J[:, 5] * w_z
        return dRi, dvi, dpi, (t_b - t_a) / NS, JR, Jv, Jp

    @staticmethod
    def _compose(acc: Deltas, iv: Interval) -> Deltas:
        """Window deltas (R, v, p) and their theta Jacobians (A rotation right, V, P) extended
        by an interval: dR_0j = dR_0c dR_cj, dv_0j = dv_0c + dR_0c dv_cj,
        dp_0j = dp_0c + dv_0c t_cj + dR_0c dp_cj; A' = dR_cj^T A + J_R,
        V' = V - dR_0c [dv_cj]x A + dR_0c J_v, P' = P + V t_cj - dR_0c [dp_cj]x A + dR_0c J_p."""
        R, v, p, A, V, P = acc
        dRi, dvi, dpi, dt, JR, Jv, Jp = iv
        p_new = p + v * dt + R @ dpi
        P = P + V * dt - R @ hat(dpi) @ A + R @ Jp
        v_new = v + R @ dvi
        V = V - R @ hat(dvi) @ A + R @ Jv
        A = dRi.T @ A + JR
        return R @ dRi, v_new, p_new, A, V, P

    def _inv_scale(self, theta: np.ndarray) -> np.ndarray:
        out: np.ndarray = self._buffer.inv_scale * np.array([1.0, 1.0, 1.0 / (1.0 + float(theta[6]))])
        return out

    def reintegrate(self, theta: np.ndarray) -> None:
        """Re-integrate the window with the IMU errors theta (7,) removed: the new
        linearization point of its first-order Jacobians (kept for the epochs to come)."""
        eps = self.epochs
        self.theta = np.asarray(theta, dtype=float).copy()
        inv = self._inv_scale(theta)
        z = np.zeros((3, 7))
        acc = _identity_deltas()
        snaps = [(np.zeros(3), np.eye(3), z, z)]
        for a, b in zip(eps[:-1], eps[1:]):
            acc = self._compose(acc, self._interval(a[0], b[0], theta[0:6], inv))
            snaps.append((acc[2], acc[0], acc[5], acc[3]))
        self._acc = acc
        self._snaps = snaps

    def _try(self, origin_lla: np.ndarray, l_imu_gnss: np.ndarray) -> InitialState | None:
        live = self._live
        eps = self.epochs
        t0 = eps[0][0]
        t = np.array([(e[0] - t0) / NS for e in eps])
        ant = np.array([e[1] for e in eps])
        sig = np.array([e[2] for e in eps])
        g = gravity_enu(ant[:1], origin_lla)[0]

        def fit() -> tuple[AlignmentResult, np.ndarray, np.ndarray]:
            sn = self._snaps
            dP, dR = np.array([x[0] for x in sn]), np.array([x[1] for x in sn])
            Pt, At = np.array([x[2] for x in sn]), np.array([x[3] for x in sn])
            return (align_with_imu_errors(t, ant, sig, dP, dR, Pt, At, self.prior, l_imu_gnss, g,
                                          theta_hat=self.theta, prior_mean=self.prior_mean), dR, At)

        res, dR, At = fit()
        self._counters.alignment_attempts += 1
        self.tried = True
        limit = live.alignment.max_heading_sigma_deg
        # relinearize about the estimated IMU errors when they turn the window noticeably away
        # from the linearization point (a gyro bias of 0.5 deg/s over 18 s: 9 deg, and the
        # composed Jacobians are first order); the new point is kept for the epochs to come
        for _ in range(3):
            assert res.theta is not None
            d = res.theta - self.theta
            if float(np.linalg.norm(d[3:6]) * t[-1] + abs(d[6]) * math.pi) < 2e-3:
                break
            self.reintegrate(res.theta)
            res, dR, At = fit()
        assert res.cov_full is not None  # align_with_imu_errors always gives the joint covariance
        # the heading at the window's end, where the output starts, carries the gyro errors too
        J_end = np.zeros((3, 16))
        J_end[:, 0:3] = np.eye(3)
        J_end[:, 9:16] = res.R_map_imu @ dR[-1] @ At[-1]
        cov_full = res.cov_full
        cov_end = J_end @ cov_full @ J_end.T
        heading = math.degrees(max(res.heading_sigma_rad, math.sqrt(max(cov_end[2, 2], 0.0))))
        rate = (len(eps) - 1) / t[-1] if t[-1] > 0 else 0.0
        window = f"{t[-1]:.1f} s window of {len(eps)} GNSS epochs ({rate:.1f} Hz)"
        if res.variance_factor > 25.0:
            self.status = (
                f"the antenna track does not fit the IMU: variance factor {res.variance_factor:.0f} above 25 "
                f"(residual {res.residual_rms:.3f} m) over a {window}; check extrinsics.l_gnss, the IMU noise "
                "and bias settings, and the GNSS covariances")
            return None
        if heading > limit:
            self.status = (f"heading sigma {heading:.1f} deg above the {limit:g} deg limit "
                           f"(live.alignment.max_heading_sigma_deg) over a {window}")
            return None
        self.result = res
        self.status = f"aligned: heading sigma {heading:.2f} deg over a {window}"
        self._counters.alignments += 1
        R0 = res.R_map_imu
        theta = res.theta if res.theta is not None else np.zeros(7)
        gtsam = self._gtsam
        pose = gtsam.Pose3(gtsam.Rot3(R0), res.p_map_imu)
        # the fit's joint covariance (rot map, c, v0, theta) -> (rot body, trans body, vel, bias, s)
        T = np.zeros((16, 16))
        T[0:3, 0:3] = R0.T
        T[3:6, 3:6] = R0.T
        T[3:6, 0:3] = R0.T @ hat(R0 @ l_imu_gnss)
        T[6:9, 6:9] = np.eye(3)
        T[9:16, 9:16] = np.eye(7)
        cov16 = T @ cov_full @ T.T
        bias = gtsam.imuBias.ConstantBias(theta[0:3], theta[3:6])
        cov16[3:9, 3:9] += 1e-4 * np.eye(6)
        return InitialState(t0, pose, res.v_map, bias, float(theta[6]), 0.5 * (cov16 + cov16.T), list(eps[1:]))
