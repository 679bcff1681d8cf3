"""A step's trajectory as the driver, the writers and the report read it.

The estimators' results are saved as they are (``OUT/<step>/result.pkl``); the run reads them
through these views: :class:`StepTrajectory` (any step: time range, pose, modelled GNSS antenna
and 1-sigma at given times), :class:`KalmanTrajectory` (step 2, poses at the IMU samples) and
:class:`AdjustedTrajectory` (steps 3 and 6, the spline: everything the output files need).
Times are int64 ns (physical: IMU stamp - imu delay), positions map ENU m, rotations imu -> map.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from kls_fusion.errors import ConfigError

if TYPE_CHECKING:
    from kls_fusion.config import Config
    from kls_fusion.estimation.inertial.kalman import KalmanResult
    from kls_fusion.estimation.inertial.preprocess import GnssEpochs
    from kls_fusion.estimation.precision.pose_sigma import PoseSpread
    from kls_fusion.estimation.steps.gnss_imu import GnssImuResult
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.lidar.georeference import ScannerMount
    from kls_fusion.types import PoseSamples


class StepTrajectory(Protocol):
    """The trajectory of one step's result (imu in map)."""

    def time_range_ns(self) -> tuple[int, int]:
        """(first, last) physical time (ns) the trajectory covers."""
        ...

    def trajectory_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p (n, 3) map ENU m, R (n, 3, 3) imu -> map) at times t_ns (n,) inside the time range."""
        ...

    def sigma_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(position 1-sigma (n, 3) m about map E/N/U, attitude 1-sigma (n, 3) rad about the map
        axes) at t_ns; None when the result has no precision."""
        ...

    def gnss_lever_arm(self) -> np.ndarray:
        """(3,) l_imu_gnss: the GNSS antenna in imu axes, m (estimated or the prior)."""
        ...

    def antenna_at(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) modelled antenna p + R l_imu_gnss (map ENU m) at t_ns; NaN outside the time range."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        out = np.full((t.shape[0], 3), np.nan)
        t0, t1 = self.time_range_ns()
        m = (t >= t0) & (t <= t1)
        if np.any(m):
            p, R = self.trajectory_at(t[m])
            out[m] = p + R @ np.asarray(self.gnss_lever_arm(), dtype=float)
        return out


@dataclass(frozen=True, eq=False)
class KalmanTrajectory(StepTrajectory):
    """Step 2's smoothed poses at the IMU samples: position interpolated linearly, rotation and
    1-sigma of the nearest sample."""

    result: KalmanResult

    def time_range_ns(self) -> tuple[int, int]:
        t = self.result.poses.t_ns
        return int(t[0]), int(t[-1])

    def _nearest(self, t_ns: np.ndarray) -> np.ndarray:
        """(n,) index of the sample nearest to each of t_ns (the first / last outside the range)."""
        tp = np.asarray(self.result.poses.t_ns, dtype=np.int64)
        if tp.shape[0] < 2:
            return np.zeros(t_ns.shape[0], dtype=np.int64)
        k = np.clip(np.searchsorted(tp, t_ns), 1, tp.shape[0] - 1)
        return np.where((t_ns - tp[k - 1]) < (tp[k] - t_ns), k - 1, k)

    def trajectory_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from kls_fusion.geometry.so3 import quat_to_matrix

        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        poses = self.result.poses
        tp = np.asarray(poses.t_ns, dtype=np.int64)
        tq, ts = (t - tp[0]) * 1e-9, (tp - tp[0]) * 1e-9
        p = np.stack([np.interp(tq, ts, poses.p[:, k]) for k in range(3)], axis=1)
        return p, quat_to_matrix(poses.q[self._nearest(t)])

    def sigma_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = self._nearest(np.asarray(t_ns, dtype=np.int64).reshape(-1))
        return np.asarray(self.result.sigma_position)[k], np.asarray(self.result.sigma_attitude)[k]

    def gnss_lever_arm(self) -> np.ndarray:
        return np.asarray(self.result.lever_arm, dtype=float)


@dataclass(frozen=True, eq=False)
class AdjustedTrajectory(StepTrajectory):
    """The spline trajectory and calibration of step 3 or 6 (``result``; a JointResult for step 6)
    and, for step 6, its estimated scanner mount."""

    result: GnssImuResult
    mount: ScannerMount | None = None

    def time_range_ns(self) -> tuple[int, int]:
        return self.result.time_range_ns()

    def data_range_ns(self) -> tuple[int, int]:
        """The time range of the IMU samples (where the trajectory is measured)."""
        return self.result.data_range_ns()

    def trajectory_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.result.poses(t_ns).p, self.result.rotation_matrices(t_ns)

    def sigma_at(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """From the posterior pose samples (RMS over the samples, interpolated linearly)."""
        spread = self.pose_spread
        if spread is None:
            return None
        t = np.asarray(t_ns, dtype=np.int64)
        tq, ts = (t - spread.t_ns[0]) * 1e-9, (spread.t_ns - spread.t_ns[0]) * 1e-9

        def sig(x: np.ndarray) -> np.ndarray:
            s = np.sqrt(np.mean(np.square(x), axis=0))  # (m, 3)
            return np.stack([np.interp(tq, ts, s[:, j]) for j in range(3)], axis=1)

        return sig(spread.dp), sig(spread.dtheta)

    def gnss_lever_arm(self) -> np.ndarray:
        return np.asarray(self.result.l_gnss, dtype=float)

    # -- what the output files and figures read
    def poses(self, t_ns: np.ndarray) -> PoseSamples:
        return self.result.poses(t_ns)

    def velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) velocity of the imu origin in map, m/s."""
        return self.result.velocity(t_ns)

    def angular_velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) angular velocity w.r.t. the map, imu axes, rad/s."""
        return self.result.angular_velocity(t_ns)

    def acceleration(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) acceleration of the imu origin in map, m/s^2."""
        return self.result.acceleration(t_ns)

    def rotation_matrices(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3, 3) R_map_imu."""
        return self.result.rotation_matrices(t_ns)

    def gyro_bias(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) rad/s."""
        return self.result.gyro_bias(t_ns)

    def accel_bias(self, t_ns: np.ndarray) -> np.ndarray:
        """(n, 3) m/s^2."""
        return self.result.accel_bias(t_ns)

    @property
    def t_ref_ns(self) -> int:
        """The reference epoch of the report's times in seconds (``bias_knot_times_s``, ...)."""
        return int(self.result.model.t_ref_ns)

    @property
    def pose_spread(self) -> PoseSpread | None:
        return self.result.pose_spread

    def report(self) -> dict[str, Any]:
        """The step's report (:meth:`GnssImuResult.to_report`: calibration, residuals, convergence, checks)."""
        return self.result.to_report()

    def calibration(self) -> dict[str, Any]:
        """The report's ``calibration`` section: estimates with 1-sigma, observability, pose sigmas."""
        return dict(self.result.to_report()["calibration"])

    def scanner_mount(self, cfg: Config) -> ScannerMount:
        """The estimated scanner mount (step 6), else the config's."""
        from kls_fusion.lidar.georeference import ScannerMount

        return self.mount if self.mount is not None else ScannerMount.from_config(cfg)

    def navigation_sigma(self, t_ns: np.ndarray, frame: LocalFrame) -> np.ndarray | None:
        """(n, 9) 1-sigma at t_ns (:func:`~kls_fusion.io.trajectory_formats.navigation_sigma`: position,
        velocity, roll / pitch / heading) interpolated from the posterior samples; None without them."""
        from kls_fusion.io.trajectory_formats import navigation_sigma

        spread = self.pose_spread
        if spread is None:
            return None
        sig = navigation_sigma(self.poses(spread.t_ns), spread.dp, spread.dv, spread.dtheta, frame)
        tq, ts = (t_ns - spread.t_ns[0]) * 1e-9, (spread.t_ns - spread.t_ns[0]) * 1e-9
        return np.stack([np.interp(tq, ts, sig[:, j]) for j in range(sig.shape[1])], axis=1)


# ------------------------------------------------------------------------ sampling


def sample_rate(hz: object, key: str) -> float:
    """A sample rate from the config: ConfigError naming ``key`` unless finite and positive."""
    try:
        value = float(hz) if isinstance(hz, (int, float, str)) else float("nan")
    except ValueError:
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise ConfigError(f"{key} must be a positive rate in Hz, got {hz!r}")
    return value


def check_rates(cfg: Config) -> None:
    """The sample rates of the outputs (before anything runs: no step can fail on them later)."""
    sample_rate(cfg.solver.output_rate_hz, "solver.output_rate_hz")
    sample_rate(cfg.lidar.trajectory_sample_hz, "lidar.trajectory_sample_hz")


def output_times(cfg: Config, traj: AdjustedTrajectory) -> np.ndarray:
    """Sample times (ns) of the trajectory outputs: solver.output_rate_hz over the IMU data's range."""
    t0, t1 = traj.data_range_ns()
    step = int(round(1e9 / sample_rate(cfg.solver.output_rate_hz, "solver.output_rate_hz")))
    return np.arange(t0, t1 + 1, step, dtype=np.int64)


# ------------------------------------------------------------------------ GNSS fit


@dataclass(frozen=True, eq=False)
class GnssFit:
    """The used GNSS epochs within a trajectory's time range: t_ns (n,) int64; residual (n, 3) map
    ENU m, measured - modelled antenna; cov (n, 3, 3) m^2, the reported covariance over the weight."""

    t_ns: np.ndarray
    residual: np.ndarray
    cov: np.ndarray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])


def gnss_fit(epochs: GnssEpochs, traj: StepTrajectory) -> GnssFit:
    """The fit of ``traj`` to the GNSS epochs the adjustment used (keep, weight > 0) within its range."""
    t0, t1 = traj.time_range_ns()
    m = epochs.keep & (epochs.weight > 0) & (epochs.t_ns >= t0) & (epochs.t_ns <= t1)
    t = epochs.t_ns[m]
    return GnssFit(t, epochs.enu[m] - traj.antenna_at(t), epochs.cov[m] / epochs.weight[m][:, None, None])
