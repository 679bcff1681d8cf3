"""The smoother session: GTSAM's IncrementalFixedLagSmoother over IMU keyframes.

Model (MATH.md; docs/live_engine.md): keyframes ``X(k)`` (Pose3 imu in map), ``V(k)`` (map
velocity), ``B(k)`` (accelerometer + gyro bias) joined by a
:func:`~kls_fusion.live.factors.scaled_imu_factor` on ``PreintegratedCombinedMeasurements``
(gravity at the keyframe's position, the Earth rate as ``omegaCoriolis``); the run's gyro-z
scale error ``S(0)`` and, with ``extrinsics.estimate_l_gnss``, the lever arm ``L(0)`` (imu
axes) kept out of marginalization by refreshing their timestamps; GNSS epochs as
``GPSFactorArm`` / ``GPSFactorArmCalib``.  A session starts from a joint Gaussian prior on
the first keyframe (:func:`~kls_fusion.live.factors.joint_prior_factor`) and restarts from
the joint marginal of the newest keyframe (bounded memory, a timing change); an update that
throws restarts it from the prediction with its covariance doubled within sane bounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.estimation.calibration.priors import gyro_bias_prior, gyro_scale_prior
from kls_fusion.geometry.earth import gravity_enu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.covariance import propagate_pose_cov
from kls_fusion.live.factors import _bias, joint_prior_factor, scaled_imu_factor
from kls_fusion.live.imu_buffer import NS, ImuBuffer, ImuNoise, combined_params


@dataclass
class Keyframe:
    """The newest keyframe: smoother index, physical time, estimates and marginals."""

    index: int
    t_ns: int
    pose: Any  # gtsam.Pose3
    vel: np.ndarray
    bias: Any  # gtsam.imuBias.ConstantBias
    cov_pose: np.ndarray  # (6, 6) GTSAM tangent
    cov_vel: np.ndarray  # (3, 3)
    nav: Any = None  # gtsam.NavState
    R: np.ndarray = field(default_factory=lambda: np.eye(3))


@dataclass
class Prediction:
    """The IMU interval from keyframe ``kf`` to ``t_ns``: its preintegration ``pim``, the mean
    corrected gyro z rate ``w_z`` (rad/s) and the predicted ``nav`` (gtsam.NavState)."""

    kf: Keyframe
    t_ns: int
    pim: Any
    w_z: float
    nav: Any

    def pose_cov(self) -> np.ndarray:
        """Predicted pose covariance (6, 6), ROS order about map axes."""
        kf, pim = self.kf, self.pim
        return propagate_pose_cov(kf.R, self.nav.attitude().matrix(), pim.deltaPij(), pim.deltaTij(), kf.cov_pose,
                                  kf.cov_vel, pim.preintMeasCov())


def bounded(cov: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Symmetric ``cov`` with its eigenvalues clipped to [lo, hi]."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    out: np.ndarray = (U * np.clip(w, lo, hi)) @ U.T
    return out


class SmootherSession:
    """One GTSAM fixed-lag smoother at a time, its newest :class:`Keyframe` and the run's
    calibration states: gyro-z scale error ``s_hat`` (variance ``s_var``) and the lever arm
    ``l_imu_gnss`` (3,) m imu axes (covariance ``l_var``).  ``epoch_ns``: the stamp the
    smoother's float seconds count from.  The joint state vector (dim 16 or 19): Pose3
    tangent (rot, trans body), velocity (map), bias (acc, gyro), s, [l_gnss]."""

    def __init__(self, gtsam: Any, cfg: Config, buffer: ImuBuffer, noise: ImuNoise, counters: EngineCounters) -> None:
        self._gtsam = gtsam
        self._buffer = buffer
        self._noise = noise
        self._counters = counters
        self.lag_s = cfg.live.lag_s
        self.restart_keyframes = cfg.live.restart_keyframes
        self.max_factor_slots = cfg.live.max_factor_slots
        imu = cfg.imu
        # the configured gyro priors (kls-fusion calibrate's per-axis 1-sigma; estimation.calibration.priors)
        gyro_bias_sigma = gyro_bias_prior(imu.gyro)[1]
        self.bias_prior_sigma = np.concatenate([np.full(3, imu.accel.turn_on_bias_sigma), gyro_bias_sigma])
        self.scale_sigma = max(float(gyro_scale_prior(imu.gyro)[1][2]), 1e-6)  # the gyro-z scale
        self.l_gnss_sigma = cfg.extrinsics.l_gnss_sigma
        self.est_lever = bool(cfg.extrinsics.estimate_l_gnss)
        self.dim = 19 if self.est_lever else 16  # X(6) V(3) B(6) S(1) [L(3)]
        self.l_imu_gnss = np.asarray(cfg.extrinsics.l_gnss, dtype=float)  # current estimate
        # only the horizontal lever arm is observable from the head's rotation; the vertical
        # part trades off against the (slowly varying) GNSS height error: kept nominal (1 mm)
        self.l_var = np.diag([cfg.extrinsics.l_gnss_sigma**2] * 2 + [1e-6])
        self.s_hat = 0.0
        self.s_var = self.scale_sigma**2
        self.frame: LocalFrame | None = None
        self.w_ie = np.zeros(3)
        self.epoch_ns: int | None = None
        self.smoother: Any = None
        self.kf: Keyframe | None = None
        self.kf_since_restart = 0
        self._params_cache: dict[tuple[int, ...], Any] = {}

    def clear(self) -> None:
        """No smoother (an engine reset); the lever arm estimate is kept."""
        self.epoch_ns = None
        self.smoother = None
        self.kf = None
        self.kf_since_restart = 0
        self.s_hat = 0.0
        self.s_var = self.scale_sigma**2

    def set_frame(self, frame: LocalFrame, w_ie: np.ndarray) -> None:
        self.frame = frame
        self.w_ie = w_ie

    def calibration_health(self, gyro_inv_scale_z: float) -> dict[str, Any]:
        """The calibration states for the diagnostics: the gyro-z scale factor (with the fixed
        prior correction ``gyro_inv_scale_z`` undone) and its sigma, the lever arm and its sigma."""
        return {"gyro_z_scale": float((1.0 + self.s_hat) / gyro_inv_scale_z),
                "gyro_z_scale_sigma_ppm": float(math.sqrt(max(self.s_var, 0.0)) * 1e6),
                "l_gnss": [round(float(x), 4) for x in self.l_imu_gnss],
                "l_gnss_sigma_m": float(math.sqrt(max(np.trace(self.l_var) / 3.0, 0.0)))}

    def rel_s(self, t_ns: int) -> float:
        return (t_ns - (self.epoch_ns or 0)) / NS

    def params(self, p_map: np.ndarray) -> Any:
        """Preintegration parameters with the local gravity vector (cached on a 100 m grid)."""
        key = tuple(int(round(x / 100.0)) for x in p_map)
        prm = self._params_cache.get(key)
        if prm is None:
            assert self.frame is not None
            g = gravity_enu(np.asarray(p_map, dtype=float)[None], self.frame.origin_lla)[0]
            prm = combined_params(self._gtsam, g, self._noise, self.w_ie)
            if len(self._params_cache) > 256:
                self._params_cache.clear()
            self._params_cache[key] = prm
        return prm

    def size(self) -> tuple[int, int]:
        """(factor slots, values) held by the smoother now, (0, 0) before it starts."""
        if self.smoother is None:
            return 0, 0
        return int(self.smoother.getFactors().size()), int(self.smoother.calculateEstimate().size())

    def restart_due(self) -> bool:
        """Every live.restart_keyframes keyframes if set, and when the graph holds more than
        live.max_factor_slots (checked every 64 keyframes)."""
        n = self.kf_since_restart
        return (self.restart_keyframes > 0 and n >= self.restart_keyframes) or (
            n % 64 == 0 and self.smoother.getFactors().size() > self.max_factor_slots)

    def _new_smoother(self) -> Any:
        gtsam = self._gtsam
        prm = gtsam.ISAM2Params()
        prm.setRelinearizeThreshold(0.01)
        prm.relinearizeSkip = 1
        prm.findUnusedFactorSlots = True  # keeps the factor graph bounded (docs/live_engine.md, "Bounded memory")
        # Cholesky throws "indeterminant system" after ~20 s without GNSS (the bias random
        # walk is 1e-10 of the growing pose variance); QR on the square-root system does not
        prm.setFactorization("QR")
        return gtsam.IncrementalFixedLagSmoother(self.lag_s, prm)

    def start(self, t_ns: int, pose: Any, vel: np.ndarray, bias: Any, scale: float, cov: np.ndarray,
              index: int | None = None) -> None:
        """A new smoother whose first keyframe ``index`` at t_ns has the joint prior N(state, cov)
        (cov (dim, dim) in the order of the class doc)."""
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        k = 0 if index is None else index
        self.smoother = self._new_smoother()
        extra = [(S(0), np.array([float(scale)]))]
        if self.est_lever:
            extra.append((L(0), self.l_imu_gnss.copy()))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(joint_prior_factor((X(k), V(k), B(k)), pose, vel, bias, extra, cov))
        values = gtsam.Values()
        values.insert(X(k), pose)
        values.insert(V(k), np.asarray(vel, dtype=float))
        values.insert(B(k), bias)
        ts = self.rel_s(t_ns)
        stamps = {X(k): ts, V(k): ts, B(k): ts}
        for key, val in extra:
            values.insert(key, val)
            stamps[key] = ts
        self.smoother.update(graph, values, stamps)
        self.kf_since_restart = 0
        self.s_hat = float(scale)
        self.s_var = float(cov[15, 15])
        if self.est_lever:
            self.l_var = cov[16:19, 16:19].copy()
        self._set_keyframe(k, t_ns, pose, np.asarray(vel, dtype=float), bias, cov[0:6, 0:6], cov[6:9, 6:9])

    def _set_keyframe(self, k: int, t_ns: int, pose: Any, vel: np.ndarray, bias: Any,
                      cov_pose: np.ndarray, cov_vel: np.ndarray) -> None:
        self.kf = Keyframe(k, t_ns, pose, vel, bias, cov_pose, cov_vel,
                           nav=self._gtsam.NavState(pose, vel), R=pose.rotation().matrix())
        self._buffer.prune_before(t_ns + self._buffer.delay_ns)

    def joint_marginal(self) -> np.ndarray:
        """Joint covariance of the newest (X, V, B), S (and L), from the smoother's factor graph."""
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        kf = self.kf
        assert kf is not None
        keys = [X(kf.index), V(kf.index), B(kf.index), S(0)] + ([L(0)] if self.est_lever else [])
        off = np.cumsum([0, 6, 3, 6, 1] + ([3] if self.est_lever else []))
        try:
            graph = gtsam.NonlinearFactorGraph()
            factors = self.smoother.getFactors()
            for i in range(factors.size()):
                f = factors.at(i)
                if f is not None:
                    graph.add(f)
            marg = gtsam.Marginals(graph, self.smoother.calculateEstimate())
            jm = marg.jointMarginalCovariance(gtsam.KeyVector(keys))
            cov = np.zeros((self.dim, self.dim))
            for a, ka in enumerate(keys):
                for b, kb in enumerate(keys):
                    cov[off[a]:off[a + 1], off[b]:off[b + 1]] = jm.at(ka, kb)
            return cov
        except RuntimeError:
            cov = np.zeros((self.dim, self.dim))
            cov[0:6, 0:6] = kf.cov_pose
            cov[6:9, 6:9] = kf.cov_vel
            cov[9:15, 9:15] = self.smoother.marginalCovariance(B(kf.index))
            cov[15, 15] = self.s_var
            if self.est_lever:
                cov[16:19, 16:19] = self.l_var
            return cov

    def restart(self, inflate: np.ndarray | None = None, pose: Any = None) -> None:
        """New smoother from the joint marginal of the newest keyframe (+ ``inflate``).

        ``pose`` replaces the keyframe's pose estimate (a timing correction)."""
        kf = self.kf
        assert kf is not None
        cov = self.joint_marginal()
        if inflate is not None:
            cov = cov + inflate
        self._counters.restarts += 1
        self.start(kf.t_ns, kf.pose if pose is None else pose, kf.vel, kf.bias, self.s_hat, cov, index=kf.index)

    def retime(self, d_s: float, omega: np.ndarray, delay_sigma_s: float) -> None:
        """Restart after the IMU delay changed by d_s: the attitude advanced by omega d_s.

        Integrated with a delay too small by d, the attitude at (physical) t is about the true
        one at t - d: R_true(t) ~= R_est(t) Exp(omega_body d) (omega (3,) rad/s body,
        bias-corrected).  Its uncertainty is inflated by half the correction (GNSS may
        already have pulled part of it) and by the delay's sigma times the rate."""
        gtsam = self._gtsam
        assert self.kf is not None
        rot = omega * d_s
        pose = self.kf.pose.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rot), np.zeros(3)))
        infl = np.zeros((self.dim, self.dim))
        infl[0:3, 0:3] = np.diag((0.5 * rot) ** 2 + (delay_sigma_s * np.abs(omega)) ** 2 + 1e-10)
        self.restart(infl, pose=pose)

    def predict(self, t_new: int) -> Prediction:
        """Preintegrate from the newest keyframe to physical t_new and predict with the
        current scale estimate folded into the gyro-z bias."""
        kf = self.kf
        assert kf is not None
        pim = self._gtsam.PreintegratedCombinedMeasurements(self.params(kf.pose.translation()), kf.bias)
        w_z = self._buffer.integrate(pim, kf.t_ns, t_new)
        shift = np.zeros(6)
        shift[5] = self.s_hat * w_z
        b_eff = _bias(kf.bias.vector() + shift)
        return Prediction(kf, t_new, pim, w_z, pim.predict(kf.nav, b_eff))

    def update(self, pred: Prediction, factors: list[Any], gnss: tuple[np.ndarray, np.ndarray] | None) -> bool:
        """Add keyframe k+1 at ``pred.t_ns`` with its IMU factor, ``factors`` and the GNSS epoch
        (antenna ENU (3,) m, cov (3, 3) m^2) if given, and update.  False when the update threw:
        the session then restarted from the prediction."""
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        kf = pred.kf
        k, k1 = kf.index, kf.index + 1
        t_new = pred.t_ns
        graph = gtsam.NonlinearFactorGraph()
        graph.add(scaled_imu_factor((X(k), V(k), X(k1), V(k1), B(k), B(k1), S(0)), pred.pim, pred.w_z))
        for f in factors:
            graph.add(f)
        if gnss is not None:
            enu, cov_g = gnss
            noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov_g + cov_g.T))
            if self.est_lever:
                graph.add(gtsam.GPSFactorArmCalib(X(k1), L(0), enu, noise))
            else:
                graph.add(gtsam.GPSFactorArm(X(k1), enu, self.l_imu_gnss, noise))
        values = gtsam.Values()
        values.insert(X(k1), pred.nav.pose())
        values.insert(V(k1), pred.nav.velocity())
        values.insert(B(k1), kf.bias)
        ts = self.rel_s(t_new)
        try:
            stamps = {X(k1): ts, V(k1): ts, B(k1): ts, S(0): ts}
            if self.est_lever:
                stamps[L(0)] = ts
            self.smoother.update(graph, values, stamps)
            sm = self.smoother
            pose = sm.calculateEstimatePose3(X(k1))
            vel = sm.calculateEstimateVector(V(k1))
            bias = sm.calculateEstimateConstantBias(B(k1))
            s_hat = float(sm.calculateEstimateVector(S(0))[0])
            l_hat = sm.calculateEstimateVector(L(0)) if self.est_lever else self.l_imu_gnss
            cov_pose = sm.marginalCovariance(X(k1))
            # the velocity marginal only enters the output covariance over < 0.4 s: refresh it
            # every 4th keyframe while GNSS is in use (0.3 ms each), every keyframe without
            cov_vel = sm.marginalCovariance(V(k1)) if (gnss is None or k1 % 4 == 0) else kf.cov_vel
        except RuntimeError:
            self._counters.update_failures += 1
            self._restart_from(pred)
            return False
        self.s_hat = s_hat
        self.l_imu_gnss = np.asarray(l_hat, dtype=float)
        self._set_keyframe(k1, t_new, pose, vel, bias, cov_pose, cov_vel)
        self.kf_since_restart += 1
        if self.kf_since_restart % 16 == 0:
            try:
                self.s_var = float(sm.marginalCovariance(S(0))[0, 0])
                if self.est_lever:
                    self.l_var = sm.marginalCovariance(L(0))
            except RuntimeError:
                self._counters.update_failures += 1
        return True

    def _restart_from(self, pred: Prediction) -> None:
        """Indeterminant system or a marginalization failure: restart from the prediction with
        its covariance doubled (kept within sane bounds so failures cannot compound)."""
        kf = pred.kf
        R_pred = pred.nav.attitude().matrix()
        P = pred.pose_cov()
        cov = np.zeros((self.dim, self.dim))
        cov[0:3, 0:3] = bounded(R_pred.T @ P[3:6, 3:6] @ R_pred * 2.0, 1e-8, 0.1)
        cov[3:6, 3:6] = bounded(R_pred.T @ P[0:3, 0:3] @ R_pred * 2.0, 1e-6, 1e4)
        cov[6:9, 6:9] = bounded(kf.cov_vel * 2.0, 1e-4, 100.0)
        cov[9:15, 9:15] = np.diag(self.bias_prior_sigma**2) * 0.25
        cov[15, 15] = min(max(self.s_var * 2.0, 1e-10), self.scale_sigma**2)
        if self.est_lever:
            cov[16:19, 16:19] = bounded(self.l_var * 2.0, 1e-8, self.l_gnss_sigma**2)
        self.start(pred.t_ns, pred.nav.pose(), pred.nav.velocity(), kf.bias, self.s_hat, cov, index=kf.index + 1)
