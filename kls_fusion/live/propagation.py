"""IMU-rate output between keyframes: the newest keyframe's state propagated sample by sample.

Model: a GTSAM ``PreintegratedCombinedMeasurements`` from the last keyframe (its bias held)
through every stored sample, extended per new sample with the trapezoid rule in the map
frame (:func:`~kls_fusion.live.imu_buffer.trapezoid_accel`); the gyro corrected by the
fixed prior scale and the smoother's gyro-z scale estimate.  The pose covariance is the
keyframe's marginal propagated with the preintegration covariance
(:func:`~kls_fusion.live.covariance.propagate_pose_cov`), computed only when read.  See the
docs/live_engine.md, "Model", and MATH.md, "Strapdown model".
"""
from __future__ import annotations

from typing import Any

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.live.covariance import propagate_pose_cov
from kls_fusion.live.imu_buffer import NS, ImuBuffer, trapezoid_accel
from kls_fusion.live.smoother import Keyframe


class LivePose:
    """Pose of ``imu`` in ``map`` at physical time ``t_ns`` (a pose per IMU sample).

    p (3,) m, q (4,) xyzw imu -> map, v (3,) m/s map, omega (3,) rad/s bias-corrected body
    rate; ``cov`` (6, 6) ROS order (x, y, z, rotX, rotY, rotZ) about map axes, computed
    on first access; ``state`` one of the engine states.
    """

    __slots__ = ("t_ns", "p", "q", "v", "omega", "state", "_cov", "_cov_args")

    def __init__(self, t_ns: int, p: np.ndarray, q: np.ndarray, v: np.ndarray, omega: np.ndarray,
                 state: str, cov_args: tuple[Any, ...]) -> None:
        self.t_ns = t_ns
        self.p = p
        self.q = q
        self.v = v
        self.omega = omega
        self.state = state
        self._cov: np.ndarray | None = None
        self._cov_args = cov_args

    @property
    def cov(self) -> np.ndarray:
        if self._cov is None:
            self._cov = propagate_pose_cov(*self._cov_args)
        return self._cov

    @property
    def R_map_imu(self) -> np.ndarray:
        """Rotation (3, 3) imu -> map of ``q``."""
        return so3.quat_to_matrix(self.q)


class OutputPropagator:
    """The propagation from keyframe ``kf`` to the newest sample (physical ``t`` ns);
    ``acc``, ``gyr`` (3,) the measurement at ``t`` (gyro corrected by ``inv_scale``)."""

    def __init__(self, gtsam: Any, buffer: ImuBuffer) -> None:
        self._gtsam = gtsam
        self._buffer = buffer
        self.pim: Any = None
        self.kf: Keyframe | None = None
        self.t = 0
        self.acc = np.zeros(3)
        self.gyr = np.zeros(3)
        self.inv_scale = buffer.inv_scale.copy()
        self.last_pose: LivePose | None = None

    def clear(self) -> None:
        self.pim = None
        self.t = 0
        self.last_pose = None

    def rebuild(self, kf: Keyframe, params: Any, s_hat: float, state: str) -> LivePose:
        """Re-integrate from keyframe ``kf`` through all stored samples with the gyro-z scale
        error ``s_hat``; ``params`` the keyframe's preintegration parameters."""
        buf = self._buffer
        self.kf = kf
        self.pim = self._gtsam.PreintegratedCombinedMeasurements(params, kf.bias)
        self.inv_scale = buf.inv_scale * np.array([1.0, 1.0, 1.0 / (1.0 + s_hat)])
        newest = buf.last_t() - buf.delay_ns
        if newest > kf.t_ns:
            buf.integrate(self.pim, kf.t_ns, newest, self.inv_scale)
            self.t = newest
        else:
            self.t = kf.t_ns
        self.acc, self.gyr = buf.measurement_at(self.t, self.inv_scale)
        return self.pose(state)

    def step(self, t_phys: int, gyro: np.ndarray, accel: np.ndarray, state: str) -> LivePose:
        """Extend by one raw sample at physical t_phys (after ``t``); the pose there."""
        gc = gyro * self.inv_scale
        dt = (t_phys - self.t) / NS
        gm = 0.5 * (gc + self.gyr)
        self.pim.integrateMeasurement(trapezoid_accel(self.acc, accel, gm * dt), gm, dt)
        self.t = t_phys
        self.acc = accel
        self.gyr = gc
        return self.pose(state)

    def pose(self, state: str) -> LivePose:
        kf = self.kf
        assert kf is not None
        pim = self.pim
        nav = pim.predict(kf.nav, kf.bias)
        p = nav.position()
        R_t = nav.attitude()
        q = R_t.toQuaternion().coeffs()
        omega = self.gyr - kf.bias.gyroscope()
        pose = LivePose(
            self.t, p, q, nav.velocity(), omega, state,
            (kf.R, R_t.matrix(), pim.deltaPij(), pim.deltaTij(), kf.cov_pose, kf.cov_vel, pim.preintMeasCov()),
        )
        self.last_pose = pose
        return pose
