"""The live engine: a GTSAM fixed-lag smoother over IMU keyframes with GNSS lever-arm factors.

Fed with plain containers (no ROS): ``add_imu`` per sample (returns the propagated pose of
``imu`` in ``map`` at that sample), ``add_gnss`` (NavSatFix batches), ``add_frame_angles``
(encoder).  Everything inside is int64 nanoseconds of *physical* time (IMU stamp minus
the IMU delay); the maths uses float64 seconds relative to the first IMU stamp.

Model (MATH.md): keyframes ``X(k)`` (Pose3 imu in map, ENU), ``V(k)`` (map velocity),
``B(k)`` (accelerometer + gyro bias) at the GNSS epochs (and every 1/keyframe_rate_hz
without GNSS), joined by ``CombinedImuFactor`` on ``PreintegratedCombinedMeasurements``
whose noise comes from the configured Allan parameters (``imu.*_noise_density`` as white
noise densities, ``imu.*_bias_random_walk`` as bias random walks inflated by
``live.bias_random_walk_factor``), gravity ``gravity_enu`` at the keyframe's position
(normal gravity, ellipsoid-normal direction) and the Earth rate as GTSAM's
``omegaCoriolis``.  GNSS epochs enter as ``GPSFactorArm`` (antenna = p + R l_gnss) after
an innovation gate (chi^2 of the residual against the predicted covariance plus the fix
covariance).  IMU samples are integrated with the trapezoid rule in the map frame (the
interval's end sample rotated into its start frame before averaging, see
:func:`_trapezoid_accel`), split by linear interpolation at keyframe times.

Initialisation from any heading: :mod:`kls_fusion.live.alignment` (closed-form Wahba fit
of the antenna track to the preintegrated IMU; the rotating head makes the antenna circle,
which reveals heading even without vehicle acceleration).  The fit also estimates the
accelerometer bias, the gyro bias and the gyro-z scale error with the configured turn-on
and scale sigmas as priors (:func:`~kls_fusion.live.alignment.align_with_imu_errors`,
relinearized about them when they turn the window by more than 2 mrad): an
automotive-grade gyro's 0.5 deg/s turn-on bias tilts gravity by metres within the window,
and neither an attitude-only fit nor a fixed drift allowance (bias + scale x 200 deg/s)
copes with that at 1 Hz GNSS.  The window is accepted when it holds >= 4 epochs over
>= live.alignment.min_s, its variance factor is <= 25 and the heading sigma, at its start and
propagated to its end with the IMU-error covariance, is <= live.alignment.max_heading_sigma_deg;
:meth:`LiveEngine.not_aligned_reason` says which of these fails, with the numbers.  The
smoother then starts at the first epoch of that window from the fit's joint covariance
(attitude, position, velocity, biases, scale) and catches up over the buffered data.
Dead reckoning begins after live.gnss.outage_s without an accepted fix, and never before 2.5
GNSS periods (the median interval of the recent epochs).

Time jumps (like robot_localization's reset_on_time_jump): IMU stamps that go back beyond
the reorder buffer and keep increasing from there for 0.1 s, or jump forward by more than
live.max_time_jump_s, reset the engine (:meth:`LiveEngine.reset`: inputs and smoother
forgotten, map frame, delay and lever arm kept; waiting and aligning again); GNSS stamps
more than live.reorder_buffer_s away from the newest IMU stamp are dropped, and three in
a row reset a tracking engine (an IMU clock jump smaller than live.max_time_jump_s).
After any IMU gap longer than the reorder buffer the output holds until a GNSS fix after
it agrees with the IMU's stamps.  Each event is a sentence in :attr:`LiveEngine.events`,
each reset an entry of :attr:`LiveEngine.time_jumps` and of ``counters.time_jump_resets``.
Jumps within the reorder buffer are not detected (they read as out-of-order samples).

Gyro z scale: the head turns at +-150 deg/s, so a scale error of a few hundred ppm is a
gyro-z "bias" that flips at every reversal; it is a smoother state ``S`` (one Vector1 for
the run, kept out of marginalization by refreshing its timestamp) entering every IMU
factor (:func:`kls_fusion.live.factors.scaled_imu_factor`), with the prior
``imu.gyro.scale_prior_ppm`` / ``imu.gyro.scale_sigma_ppm``.  The fixed per-axis prior
scale is removed from the gyro before preintegration.

GNSS lever arm: with ``extrinsics.estimate_l_gnss`` it is a state ``L`` (Point3, imu axes,
prior ``extrinsics.l_gnss`` / ``l_gnss_sigma`` horizontally, 1 mm vertically: the vertical
part is indistinguishable from a GNSS height error) in ``GPSFactorArmCalib``: the antenna's
circle about the head's axis makes it observable, and a nominal lever arm a few mm off
would otherwise bias the heading (an error dl across l rotates the fitted circle by
|l x dl| / |l|^2, 1.6 deg for 9 mm on a 12 cm arm).

Timing: the IMU delay is estimated online from the head's reversals
(:mod:`kls_fusion.live.imu_timing`, encoder vs gyro) when ``live.estimate_imu_timing``;
until the first reversal the configured ``imu.delay_s`` is used.  A changed estimate
restarts the smoother from the current marginal, with the orientation advanced by
``omega * (new - old delay)`` (the attitude integrated with the old delay lags by that).

Bounded memory over hours: GTSAM's fixed-lag smoothers have known marginalization and
memory-growth problems on long runs (GTSAM issues #1452, #1638, #1935, #1976).  Measured
here with gtsam 4.3: ``IncrementalFixedLagSmoother`` leaves the slots of marginalized
factors empty and its factor graph grows by ~3 slots per keyframe unless
``ISAM2Params.findUnusedFactorSlots`` is set, which keeps it bounded (used here);
``BatchFixedLagSmoother`` stays bounded but costs ~3x per update and has no marginal
covariance.  On top, the engine restarts the smoother from a joint marginal prior of the
newest state (a ``LinearContainerFactor``) when the graph exceeds
``live.max_factor_slots``, every ``live.restart_keyframes`` keyframes if set, after a
timing change, and when an update throws (indeterminant system).

Vehicle motion constraints (``live.nhc.enabled``, wheeled platforms): at every keyframe
with an encoder angle and an estimated speed above ``live.nhc.min_speed_mps``, a
:func:`~kls_fusion.live.factors.velocity_constraint_factor` on (X, V) says that the point
P = ``live.nhc.point_base`` of the vehicle (base_link axes; the rear-axle centre of a car)
moves along base x: the y and z components of its velocity in base_link axes are
N(0, ``live.nhc.sigma_lateral_mps``^2) and N(0, ``live.nhc.sigma_vertical_mps``^2).  With
R_base_imu = Rz(encoder angle + extrinsics.encoder_offset_deg), the imu origin at
l = ``extrinsics.l_base_imu`` (imu axes) from the base origin on the head's axis, omega the
imu's rate w.r.t. map (imu axes: gyro at the keyframe, scale- and bias-corrected, minus the
Earth rate) and the base's rate omega_b = R_base_imu omega - theta_dot e_z (theta_dot from
the encoder over +-10 ms):

    R_map_base^T v_P = R_base_imu R_map_imu^T v_imu - R_base_imu (omega x l) + omega_b x P.

The two lever terms are constants of the factor.  They matter: the head turns at 2.6 rad/s,
so a 4 cm offset of the imu from the axis moves it at 0.1 m/s, and at 0.9 rad/s of yaw a
point 0.6 m ahead of the rear axle slides sideways at 0.55 m/s.  Keyframes keep coming at
``live.keyframe_rate_hz`` without GNSS, so the constraint acts through an outage.  The
constraint ties the velocity's direction to the base's heading, so it also turns a heading
error into cross-track drift: measured on the simulated bike, an IMU delay estimated 6 ms
off (0.9 deg of heading at 150 deg/s) makes a 30 s outage worse with it (2.15 m against
0.29 m), while with the right delay it helps (0.08 m against 0.29 m).  No zero-velocity
constraint at standstill: on the rotating head a standstill test needs the head's own
motion removed (encoder rate, the offset imu's centripetal and reversal accelerations) and
thresholds that depend on the vehicle's idle vibration; below the speed gate only the IMU
factors act.

Out-of-order input: a reorder buffer of ``live.reorder_buffer_s``: GNSS epochs wait
until the newest IMU sample is that much later; IMU samples older than the newest but
newer than the last keyframe are inserted in order (the output propagation is redone);
older ones, and GNSS epochs older than the last keyframe, are dropped and counted.
"""
from __future__ import annotations

import heapq
import itertools
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.config import Config
from kls_fusion.errors import ConfigError
from kls_fusion.geometry.earth import earth_rate_enu, gravity_enu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.live.alignment import AlignmentResult, align_with_imu_errors
from kls_fusion.live.covariance import propagate_pose_cov
from kls_fusion.live.factors import _bias, joint_prior_factor, scaled_imu_factor, velocity_constraint_factor
from kls_fusion.live.gnss import FIXED, FLOAT, classify_fixes
from kls_fusion.live.imu_timing import ReversalCalibrator, TimingEstimate
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples

NS = 1_000_000_000

WAITING = "waiting"  # no usable GNSS yet
ALIGNING = "aligning"
TRACKING = "tracking"
DEAD_RECKONING = "dead_reckoning"  # tracking without accepted GNSS for > live.gnss.outage_s (>= 2.5 GNSS periods)
STATE_CODES = {WAITING: 0, ALIGNING: 1, TRACKING: 2, DEAD_RECKONING: 3}


def _gtsam() -> Any:
    import gtsam

    return gtsam


def _trapezoid_accel(a0: np.ndarray, a1: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Specific force to hand GTSAM for an interval whose end samples are a0, a1 (..., 3).

    GTSAM applies an interval's acceleration in the body frame at its *start*; the body
    turns by ``phi`` (the gyro increment, ..., 3) over the interval, 6.5 mrad per 400 Hz
    sample on the rotating head.  Averaging a0 and a1 as they are (two different frames)
    biases the integration by (dt/2) omega x a: 0.36 m after 30 s of dead reckoning on a
    head turning at 150 deg/s (measured).  Here a1 is rotated into the start frame first,
    Exp(phi) a1 (second order), which makes it the trapezoid rule in the map frame
    (0.6 mm after 30 s on noise-free data).
    """
    if np.ndim(a1) == 1:  # the per-sample path: plain floats beat np.cross 5x on 3-vectors
        p0, p1, p2 = phi.tolist()
        x, y, z = a1.tolist()
        c0, c1, c2 = p1 * z - p2 * y, p2 * x - p0 * z, p0 * y - p1 * x
        d0, d1, d2 = p1 * c2 - p2 * c1, p2 * c0 - p0 * c2, p0 * c1 - p1 * c0
        return 0.5 * (a0 + np.array([x + c0 + 0.5 * d0, y + c1 + 0.5 * d1, z + c2 + 0.5 * d2]))
    c = np.cross(phi, a1)
    return 0.5 * (a0 + a1 + c + 0.5 * np.cross(phi, c))


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors (np.cross costs ~20 us on 3-vectors, this ~2 us)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _skew3(v: np.ndarray) -> np.ndarray:
    """[v]x (3, 3) of a 3-vector."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _bounded(cov: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Symmetric ``cov`` with its eigenvalues clipped to [lo, hi]."""
    w, U = np.linalg.eigh(0.5 * (cov + cov.T))
    return (U * np.clip(w, lo, hi)) @ U.T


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
        x, y, z, w = self.q
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])


@dataclass
class EngineCounters:
    """Event counts since the engine started."""

    imu: int = 0
    imu_late: int = 0
    imu_duplicate: int = 0
    imu_out_of_order: int = 0
    imu_gaps: int = 0
    gnss: int = 0
    gnss_used: int = 0
    gnss_rejected: int = 0
    gnss_forced: int = 0
    gnss_late: int = 0
    gnss_low_quality: int = 0
    gnss_skipped: int = 0
    encoder: int = 0
    keyframes: int = 0
    restarts: int = 0
    update_failures: int = 0
    alignments: int = 0
    alignment_attempts: int = 0
    time_jump_resets: int = 0
    gnss_clock_mismatch: int = 0
    timing_updates: int = 0
    nhc_factors: int = 0


@dataclass
class KeyframeRecord:
    """One smoother update: physical time, wall duration (s), whether it carried a GNSS factor,
    the GNSS innovation chi^2, and the update's CPU time in this thread (s; unlike the wall
    time not inflated by other processes on a loaded machine)."""

    t_ns: int
    duration_s: float
    gnss: bool
    nis: float = float("nan")
    cpu_s: float = float("nan")


class _ImuStore:
    """Raw IMU samples sorted by stamp in growable arrays; O(1) append, prune by index."""

    def __init__(self, capacity: int = 4096) -> None:
        self.t = np.empty(capacity, dtype=np.int64)
        self.g = np.empty((capacity, 3))
        self.a = np.empty((capacity, 3))
        self.lo = 0
        self.hi = 0
        self.floor = -(2**62)  # stamp of the newest sample pruned so far

    def __len__(self) -> int:
        return self.hi - self.lo

    def _room(self) -> None:
        if self.hi < self.t.shape[0]:
            return
        n = self.hi - self.lo
        cap = max(2 * n, 4096) if n > self.t.shape[0] // 2 else self.t.shape[0]
        t, g, a = np.empty(cap, dtype=np.int64), np.empty((cap, 3)), np.empty((cap, 3))
        t[:n], g[:n], a[:n] = self.t[self.lo:self.hi], self.g[self.lo:self.hi], self.a[self.lo:self.hi]
        self.t, self.g, self.a, self.lo, self.hi = t, g, a, 0, n

    def append(self, t: int, g: np.ndarray, a: np.ndarray) -> None:
        self._room()
        self.t[self.hi] = t
        self.g[self.hi] = g
        self.a[self.hi] = a
        self.hi += 1

    def insert(self, t: int, g: np.ndarray, a: np.ndarray) -> bool:
        """Insert out of order; False if a sample with this stamp exists."""
        ts = self.t[self.lo:self.hi]
        i = int(np.searchsorted(ts, t))
        if i < ts.shape[0] and ts[i] == t:
            return False
        self._room()
        j = self.lo + i
        self.t[j + 1:self.hi + 1] = self.t[j:self.hi].copy()
        self.g[j + 1:self.hi + 1] = self.g[j:self.hi].copy()
        self.a[j + 1:self.hi + 1] = self.a[j:self.hi].copy()
        self.t[j], self.g[j], self.a[j] = t, g, a
        self.hi += 1
        return True

    def last_t(self) -> int:
        return int(self.t[self.hi - 1])

    def view(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.t[self.lo:self.hi], self.g[self.lo:self.hi], self.a[self.lo:self.hi]

    def prune_before(self, t_raw: int) -> None:
        """Drop samples older than the last one at or before ``t_raw``."""
        ts = self.t[self.lo:self.hi]
        i = int(np.searchsorted(ts, t_raw, side="right")) - 1
        if i > 0:
            self.floor = int(ts[i - 1])
            self.lo += i
        if self.lo == self.hi:
            self.lo = self.hi = 0


@dataclass
class _Keyframe:
    index: int
    t_ns: int
    pose: Any  # gtsam.Pose3
    vel: np.ndarray
    bias: Any  # gtsam.imuBias.ConstantBias
    cov_pose: np.ndarray  # (6, 6) GTSAM tangent
    cov_vel: np.ndarray  # (3, 3)
    nav: Any = None  # gtsam.NavState
    R: np.ndarray = field(default_factory=lambda: np.eye(3))


class LiveEngine:
    """Sliding-window GNSS/IMU smoother with IMU-rate output; see the module docstring.

    ``cfg``: the project configuration (sections ``imu``, ``gnss``, ``extrinsics``, ``frame``,
    ``live``).  ``origin_lla`` overrides ``frame.origin_lla``; without either the first
    fixed GNSS epoch becomes the map origin.  ``auto_update``: ``add_imu`` also runs
    :meth:`update` (the smoother); with False the caller runs it (e.g. to time the two
    parts separately, or to run the smoother at its own pace).
    """

    def __init__(self, cfg: Config, *, origin_lla: np.ndarray | list[float] | None = None,
                 auto_update: bool = True) -> None:
        gtsam = _gtsam()
        self.cfg = cfg
        self.auto_update = auto_update
        live = cfg.live
        if live.keyframe_rate_hz <= 0:
            raise ConfigError(f"config key 'live.keyframe_rate_hz' must be positive, got {live.keyframe_rate_hz}")
        if live.lag_s <= 0:
            raise ConfigError(f"config key 'live.lag_s' must be positive, got {live.lag_s}")
        self._kf_period_ns = int(NS / live.keyframe_rate_hz)
        self._reorder_ns = int(live.reorder_buffer_s * NS)
        self.l_imu_gnss = np.asarray(cfg.extrinsics.l_gnss, dtype=float)  # current estimate
        self._est_lever = bool(cfg.extrinsics.estimate_l_gnss)
        # only the horizontal lever arm is observable from the head's rotation; the vertical
        # part trades off against the (slowly varying) GNSS height error: kept nominal (1 mm)
        self._l_var = np.diag([cfg.extrinsics.l_gnss_sigma**2] * 2 + [1e-6])
        self._dim = 19 if self._est_lever else 16  # X(6) V(3) B(6) S(1) [L(3)]
        self._l_base_imu = np.asarray(cfg.extrinsics.l_base_imu, dtype=float)  # imu origin, imu axes
        self._encoder_offset = math.radians(cfg.extrinsics.encoder_offset_deg)
        self._nhc = bool(live.nhc.enabled)  # its keys are validated on config load (config._POSITIVE)
        self._nhc_sigmas = np.array([live.nhc.sigma_lateral_mps, live.nhc.sigma_vertical_mps], dtype=float)
        self._nhc_min_speed2 = float(live.nhc.min_speed_mps) ** 2
        self._nhc_point = np.asarray(live.nhc.point_base, dtype=float)
        imu = cfg.imu
        k = live.noise_inflation
        self._acc_cov = (k * imu.accel.noise_density) ** 2 * np.eye(3)
        self._gyr_cov = (k * imu.gyro.noise_density) ** 2 * np.eye(3)
        f = live.bias_random_walk_factor
        self._bacc_cov = (f * imu.accel.bias_random_walk) ** 2 * np.eye(3)
        self._bgyr_cov = (f * imu.gyro.bias_random_walk) ** 2 * np.eye(3)
        self._bias_prior_sigma = np.array([imu.accel.turn_on_bias_sigma] * 3 + [imu.gyro.turn_on_bias_sigma] * 3)

        origin = origin_lla if origin_lla is not None else (cfg.frame.origin_lla or None)
        self.frame: LocalFrame | None = LocalFrame(origin) if origin is not None else None
        self._w_ie = earth_rate_enu(self.frame.lat0_rad) if self.frame else np.zeros(3)

        # timing model: physical = stamp - delay; gyro corrected = gyro / (1 + prior scale)
        self._delay_ns = int(round(imu.delay_s * NS))
        prior_ppm = np.zeros(3)
        given = list(imu.gyro.scale_prior_ppm or [])
        if len(given) == 3:
            prior_ppm = np.asarray(given, dtype=float)
        self._gyro_inv_scale = 1.0 / (1.0 + prior_ppm * 1e-6)
        self._scale_sigma = max(imu.gyro.scale_sigma_ppm, 1.0) * 1e-6
        self._s_hat = 0.0  # residual gyro-z scale error (smoother state S)
        self._s_var = self._scale_sigma**2
        self._fast_inv_scale = self._gyro_inv_scale.copy()
        self.timing: TimingEstimate | None = None
        self._timing_pending: TimingEstimate | None = None
        self._calibrator = (
            ReversalCalibrator(max_scale_error=3.0 * self._scale_sigma) if live.estimate_imu_timing else None
        )

        if live.max_time_jump_s <= 0:
            raise ConfigError(f"config key 'live.max_time_jump_s' must be positive, got {live.max_time_jump_s}")
        self._max_jump_ns = int(live.max_time_jump_s * NS)
        self.events: deque[str] = deque(maxlen=200)  # warnings in words (time jumps, clock mismatch)
        self.time_jumps: list[dict[str, Any]] = []
        self._back_run: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._back_run_counts = (0, 0, 0)
        self._hold_since: int | None = None  # physical time of an IMU gap's end: no output until GNSS agrees
        self._mismatch_run = 0
        self._mismatch_s = 0.0
        self.state = WAITING
        self.counters = EngineCounters()
        self.keyframe_log: deque[KeyframeRecord] = deque(maxlen=200_000)
        self._epoch_ns: int | None = None
        self._store = _ImuStore()
        self._newest_raw: int | None = None
        self._gnss_heap: list[tuple[int, int, np.ndarray, np.ndarray, int]] = []
        self._gnss_seq = 0
        self._gnss_newest: int | None = None  # stamp of the newest usable epoch
        self._gnss_intervals: deque[int] = deque(maxlen=15)
        self._enc_t: deque[int] = deque(maxlen=4096)
        self._enc_a: deque[float] = deque(maxlen=4096)
        self._enc_unwrapped = 0.0
        self._enc_last: float | None = None

        self._smoother: Any = None
        self._kf: _Keyframe | None = None
        self._kf_since_restart = 0
        self._last_gnss_ns: int | None = None
        self._reject_since_ns: int | None = None
        self._fast_pim: Any = None
        self._fast_t = 0
        self._fast_acc = np.zeros(3)
        self._fast_gyr = np.zeros(3)
        self._last_pose: LivePose | None = None
        self._params_cache: dict[tuple[int, int, int], Any] = {}

        # alignment window
        self._align_epochs: list[tuple[int, np.ndarray, float]] = []
        self._align_snaps: list[tuple[np.ndarray, np.ndarray]] = []
        self._align_pim: Any = None
        self._align_t = 0
        self._align_last_try = 0
        self._align_no_imu = 0
        self.alignment: AlignmentResult | None = None
        self.align_status = "no GNSS fix yet"
        self._align_tried = False
        self._imu_first: int | None = None  # first IMU stamp since the (re)start
        self._gtsam = gtsam

    # ------------------------------------------------------------------ public API

    @property
    def origin_lla(self) -> np.ndarray | None:
        return None if self.frame is None else self.frame.origin_lla.copy()

    @property
    def delay_s(self) -> float:
        return self._delay_ns / NS

    def add_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> LivePose | None:
        """One IMU sample (raw stamp int ns, rad/s, m/s^2 in imu axes) -> the pose at it, or None.

        None while waiting/aligning, and for samples that arrive late or out of order
        (those are inserted into the window when still possible; the next pose includes them).
        """
        t_ns = int(t_ns)
        c = self.counters
        c.imu += 1
        g = np.asarray(gyro, dtype=float)
        a = np.asarray(accel, dtype=float)
        if self._calibrator is not None:
            self._calibrator.add_imu(t_ns, float(g[2]))
        newest = self._newest_raw
        if newest is not None and t_ns <= newest:
            behind = t_ns < newest - self._reorder_ns or (self._back_run and t_ns > self._back_run[-1][0])
            if behind and self._backward_jump(t_ns, g, a):
                return None
            return self._late_imu(t_ns, g, a)
        self._back_run.clear()
        if newest is not None and t_ns - newest > self._max_jump_ns:
            self._time_jump("IMU", newest, t_ns)
            newest = None
        if self._epoch_ns is None:
            self._epoch_ns = t_ns
        if self._imu_first is None:
            self._imu_first = t_ns
        if newest is not None and t_ns - newest > NS // 2:
            c.imu_gaps += 1
        if newest is not None and t_ns - newest > self._reorder_ns:
            self._imu_gap(newest, t_ns, g)
            if self._newest_raw is None:  # the gap reset the engine
                newest = None
                self._epoch_ns = self._imu_first = t_ns
        self._store.append(t_ns, g, a)
        self._newest_raw = t_ns
        if self._kf is None and len(self._store) % 1024 == 0:
            self._bound_store_before_tracking(t_ns)
        if self.auto_update:
            self._advance()
        if self.state not in (TRACKING, DEAD_RECKONING):
            return None
        tp = t_ns - self._delay_ns
        if tp <= self._fast_t:
            return self._last_pose
        gc = g * self._fast_inv_scale
        dt = (tp - self._fast_t) / NS
        gm = 0.5 * (gc + self._fast_gyr)
        self._fast_pim.integrateMeasurement(_trapezoid_accel(self._fast_acc, a, gm * dt), gm, dt)
        self._fast_t = tp
        self._fast_acc = a
        self._fast_gyr = gc
        pose = self._make_pose()
        return None if self._hold_since is not None else pose

    def update(self) -> int:
        """Release buffered GNSS epochs, align or add keyframes up to the watermark and run
        the smoother; returns the number of keyframes added."""
        before = self.counters.keyframes
        self._advance()
        return self.counters.keyframes - before

    def add_imu_batch(self, imu: ImuSamples) -> PoseSamples:
        """Feed many samples; the poses produced (one per accepted in-order sample)."""
        t_out, p_out, q_out = [], [], []
        for t, g, a in zip(imu.t_ns.tolist(), imu.gyro, imu.accel):
            pose = self.add_imu(t, g, a)
            if pose is not None and (not t_out or pose.t_ns > t_out[-1]):
                t_out.append(pose.t_ns)
                p_out.append(pose.p)
                q_out.append(pose.q)
        n = len(t_out)
        return PoseSamples(
            t_ns=np.asarray(t_out, dtype=np.int64),
            p=np.asarray(p_out, dtype=float).reshape(n, 3),
            q=np.asarray(q_out, dtype=float).reshape(n, 4),
        )

    def add_gnss(self, fixes: GnssFixes) -> None:
        """GNSS fixes (one or more); they wait in the reorder buffer until the IMU passes them."""
        n = len(fixes)
        if n == 0:
            return
        self.counters.gnss += n
        quality, cov = classify_fixes(fixes, self.cfg.gnss)
        usable = (quality == FIXED) | (quality == FLOAT)
        self.counters.gnss_low_quality += int(n - usable.sum())
        if not usable.any():
            return
        if self.frame is None:
            first = int(np.flatnonzero(quality == FIXED)[0]) if (quality == FIXED).any() else -1
            if first < 0:
                self.counters.gnss_low_quality += int(usable.sum())
                return
            self.frame = LocalFrame(fixes.lla[first])
            self._w_ie = earth_rate_enu(self.frame.lat0_rad)
        if self._newest_raw is not None:
            usable = usable & self._clock_check(fixes.t_ns)
            if not usable.any():
                return
        enu = self.frame.lla_to_enu(fixes.lla[usable])
        for t in fixes.t_ns[usable].tolist():
            if self._gnss_newest is not None and t > self._gnss_newest:
                self._gnss_intervals.append(int(t) - self._gnss_newest)
            if self._gnss_newest is None or t > self._gnss_newest:
                self._gnss_newest = int(t)
        for t, e, cv, q in zip(fixes.t_ns[usable].tolist(), enu, cov[usable], quality[usable].tolist()):
            if self._kf is not None and t <= self._kf.t_ns:
                self.counters.gnss_late += 1
                continue
            heapq.heappush(self._gnss_heap, (int(t), self._gnss_seq, e, cv, int(q)))
            self._gnss_seq += 1
        if len(self._gnss_heap) > 4096:  # a bounded buffer even if the IMU never comes
            self._gnss_heap = heapq.nsmallest(2048, self._gnss_heap)[-2048:]
            heapq.heapify(self._gnss_heap)
        if self.state == WAITING:
            self.state = ALIGNING

    def add_frame_angles(self, angles: FrameAngles) -> None:
        """Encoder angles of the head (rad, may wrap at +-pi); stamps are physical time."""
        for t, ang in zip(angles.t_ns.tolist(), angles.angle.tolist()):
            self.counters.encoder += 1
            if self._calibrator is not None:
                self._calibrator.add_encoder(t, ang)
            if self._enc_t and t <= self._enc_t[-1]:
                continue
            if self._enc_last is not None:
                self._enc_unwrapped += (ang - self._enc_last + math.pi) % (2.0 * math.pi) - math.pi
            else:
                self._enc_unwrapped = ang
            self._enc_last = ang
            self._enc_t.append(t)
            self._enc_a.append(self._enc_unwrapped)
        if self._calibrator is not None:
            est = self._calibrator.poll()
            if est is not None:
                if self._kf is None:
                    if self._timing_differs(est):
                        self._apply_timing(est)
                        self._reset_alignment(None)  # restart the alignment window with the new timing
                    self.timing = est
                else:
                    self._timing_pending = est

    def frame_angle_at(self, t_ns: int) -> float | None:
        """Unwrapped encoder angle (rad) at physical time t (linear, extrapolated <= 0.1 s)."""
        if len(self._enc_t) < 2:
            return None
        t1, t0 = self._enc_t[-1], self._enc_t[-2]
        if t_ns >= t1:
            if t_ns - t1 > NS // 10:
                return None
            a1, a0 = self._enc_a[-1], self._enc_a[-2]
            return a1 + (a1 - a0) * (t_ns - t1) / max(t1 - t0, 1)
        ts, angles = self._encoder_arrays(t_ns)
        if t_ns < ts[0]:
            return None
        return float(np.interp(t_ns, ts, angles))

    def _encoder_arrays(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, unwrapped angles) of the stored encoder samples, the newest 256 when they
        reach back before t_ns (the usual case: keyframes trail the newest input by < 0.5 s)."""
        n = len(self._enc_t)
        if n > 256 and self._enc_t[-256] < t_ns:
            ts = np.fromiter(itertools.islice(reversed(self._enc_t), 256), dtype=np.int64, count=256)[::-1]
            angles = np.fromiter(itertools.islice(reversed(self._enc_a), 256), dtype=float, count=256)[::-1]
            return ts, angles
        return np.fromiter(self._enc_t, dtype=np.int64, count=n), np.fromiter(self._enc_a, dtype=float, count=n)

    def _encoder_rate_at(self, t_ns: int, half_ns: int = NS // 100) -> tuple[float, float] | None:
        """(angle rad, rate rad/s) of the head at physical t: the angle as :meth:`frame_angle_at`
        (linear, extrapolated <= 0.1 s), the rate as the central difference over +-half_ns."""
        if len(self._enc_t) < 2 or t_ns - half_ns < self._enc_t[0] or t_ns - self._enc_t[-1] > NS // 10:
            return None
        ts, angles = self._encoder_arrays(t_ns - half_ns)
        n = ts.shape[0]
        qs = (t_ns - half_ns, t_ns, t_ns + half_ns)
        out = []
        for q, i in zip(qs, np.searchsorted(ts, qs, side="right").tolist()):
            i = min(max(i, 1), n - 1)  # segment [i - 1, i]; past the newest sample, extrapolated
            t0, t1, a0, a1 = int(ts[i - 1]), int(ts[i]), float(angles[i - 1]), float(angles[i])
            out.append(a0 + (a1 - a0) * (q - t0) / max(t1 - t0, 1))
        return out[1], (out[2] - out[0]) / (2.0 * half_ns / NS)

    def base_pose(self, pose: LivePose) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_map_base (3,), R_map_base (3, 3)) from the imu pose and the encoder angle, or None.

        R_base_imu = Rz(angle + extrinsics.encoder_offset_deg), p_map_base = p_map_imu -
        R_map_imu l_base_imu (extrinsics.l_base_imu: the imu origin from the base origin on
        the head's axis, in imu axes -- the vector that is fixed on the rotating head; the
        simulator's convention, truth/calibration.yaml).
        """
        ang = self.frame_angle_at(pose.t_ns)
        if ang is None:
            return None
        a = ang + self._encoder_offset
        c, s = math.cos(a), math.sin(a)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        R_map_base = pose.R_map_imu @ Rz.T
        return pose.p - pose.R_map_imu @ self._l_base_imu, R_map_base

    # ------------------------------------------------------------------ time jumps, reset

    def _backward_jump(self, t_ns: int, g: np.ndarray, a: np.ndarray) -> bool:
        """A sample older than the reorder window: a late one, or the first of a clock that
        jumped back.  Stamps that keep increasing from there for 0.1 s are a jump: the engine
        resets and takes them as its new start (True); until then they count as late (False)."""
        run = self._back_run
        if run and t_ns <= run[-1][0]:
            run.clear()
        c = self.counters
        if not run:  # what the run's samples will have been counted as, undone at a jump
            self._back_run_counts = (c.imu_late, c.imu_out_of_order, c.imu_duplicate)
        run.append((t_ns, g.copy(), a.copy()))
        if run[-1][0] - run[0][0] < NS // 10:
            return False
        samples = list(run)
        newest = self._newest_raw
        assert newest is not None
        self._time_jump("IMU", newest, samples[0][0])
        c.imu_late, c.imu_out_of_order, c.imu_duplicate = self._back_run_counts  # kept after all
        c.imu -= len(samples)
        for t, gg, aa in samples:
            self.add_imu(t, gg, aa)
        return True

    def _imu_gap(self, newest: int, t_ns: int, g: np.ndarray) -> None:
        """An IMU gap longer than the reorder buffer (shorter than live.max_time_jump_s).

        Tracking, the gap is bridged by interpolating the two samples around it, and the
        output holds until a GNSS fix after it agrees with the IMU's stamps (it may be a
        forward clock jump); but when the body turns by more than 45 deg across it (the
        rotating head: 0.3 s), the interpolated specific force is wrong (measured: a 0.5 s gap
        at 150 deg/s, 75 deg, leaves the smoother 0.5 m off and rejecting GNSS for seconds):
        reset.  Aligning, the window restarts after the gap."""
        gap_s = (t_ns - newest) / NS
        g_prev = self._store.g[self._store.hi - 1] if len(self._store) else g
        turn = math.degrees(float(np.linalg.norm(0.5 * (g + g_prev))) * gap_s)
        if self.state in (TRACKING, DEAD_RECKONING):
            if turn > 45.0:
                self.events.append(f"IMU gap of {gap_s:.3f} s at stamp {newest / NS:.3f} s with {turn:.0f} deg of "
                                   "rotation across it (more than 45 deg cannot be bridged): engine reset, aligning "
                                   "again")
                self.time_jumps.append({"topic": "IMU", "from_s": newest / NS, "to_s": t_ns / NS, "jump_s": gap_s,
                                        "state": self.state, "gap": True})
                self.counters.time_jump_resets += 1
                self.reset()
                return
            self._hold_since = t_ns - self._delay_ns
        elif self.state == ALIGNING and self._align_pim is not None:
            self._reset_alignment(None)

    def _clock_check(self, t_ns: np.ndarray) -> np.ndarray:
        """Mask (n,) of GNSS stamps within live.reorder_buffer_s of the newest IMU stamp
        (physical time); the others are dropped: ahead, counted as gnss_clock_mismatch;
        behind, as gnss_late (the reorder buffer is the latency the engine waits for).  Three
        in a row make a warning, and a reset when tracking: the clocks disagree (an IMU time
        jump within live.max_time_jump_s) and the output would drift off."""
        assert self._newest_raw is not None
        d = (np.asarray(t_ns, dtype=np.int64) - (self._newest_raw - self._delay_ns))
        ok = np.abs(d) <= self._reorder_ns
        for tt, dd, good in zip(np.asarray(t_ns).tolist(), d.tolist(), ok.tolist()):
            if good:
                self._mismatch_run = 0
                if self._hold_since is not None and tt >= self._hold_since:
                    self._hold_since = None
                continue
            if dd > 0:
                self.counters.gnss_clock_mismatch += 1
            else:
                self.counters.gnss_late += 1
            self._mismatch_run += 1
            self._mismatch_s = dd / NS
            if self._mismatch_run == 3:
                tracked = self.state in (TRACKING, DEAD_RECKONING)
                self._warn(f"GNSS stamps {abs(dd) / NS:.3f} s {'ahead of' if dd > 0 else 'behind'} the newest "
                           f"IMU stamp for 3 fixes (limit live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} "
                           "s): the clocks disagree or a sensor stalled; such fixes are dropped"
                           + ("; engine reset" if tracked else ""))
                if tracked:
                    newest = self._newest_raw
                    self.time_jumps.append({"topic": "GNSS", "from_s": newest / NS, "to_s": newest / NS,
                                            "jump_s": dd / NS, "state": self.state})
                    self.counters.time_jump_resets += 1
                    self.reset()
                    self._mismatch_run = 3
                    self._mismatch_s = dd / NS
                    return np.zeros(d.shape[0], dtype=bool)
        return ok

    def _warn(self, text: str) -> None:
        t = self._newest_raw
        self.events.append(text if t is None else f"at IMU stamp {t / NS:.3f} s: {text}")

    def _time_jump(self, topic: str, old_ns: int, new_ns: int) -> None:
        """Stamps of ``topic`` jumped from old_ns to new_ns: warn, count, reset."""
        dt = (new_ns - old_ns) / NS
        limit = (f"the reorder buffer live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} s" if dt < 0
                 else f"live.max_time_jump_s {self.cfg.live.max_time_jump_s:g} s")
        tracked = self.state in (TRACKING, DEAD_RECKONING)
        self.events.append(f"{topic} stamps jumped {'back' if dt < 0 else 'forward'} {abs(dt):.3f} s at stamp "
                           f"{old_ns / NS:.3f} s (beyond {limit}): engine reset"
                           + (", aligning again" if tracked else ""))
        self.time_jumps.append({"topic": topic, "from_s": old_ns / NS, "to_s": new_ns / NS, "jump_s": dt,
                                "state": self.state})
        self.counters.time_jump_resets += 1
        self.reset()

    def reset(self) -> None:
        """Forget the inputs and the smoother (a time jump): waiting for GNSS and aligning
        again.  Kept: the map frame, the IMU delay, the lever arm estimate, counters and events."""
        self.state = WAITING
        self._epoch_ns = None
        self._imu_first = None
        self._store = _ImuStore()
        self._newest_raw = None
        self._gnss_heap = []
        self._gnss_newest = None
        self._gnss_intervals.clear()
        self._enc_t.clear()
        self._enc_a.clear()
        self._enc_last = None
        self._smoother = None
        self._kf = None
        self._kf_since_restart = 0
        self._last_gnss_ns = None
        self._reject_since_ns = None
        self._fast_pim = None
        self._fast_t = 0
        self._last_pose = None
        self._s_hat = 0.0
        self._s_var = self._scale_sigma**2
        self._timing_pending = None
        if self._calibrator is not None:
            self._calibrator = ReversalCalibrator(max_scale_error=3.0 * self._scale_sigma)
        self._reset_alignment(None)
        self._align_theta = np.zeros(7)
        self._align_last_try = 0
        self._align_tried = False
        self._mismatch_run = 0
        self._hold_since = None
        self.align_status = "reset after a time jump; no GNSS fix since"

    @property
    def gnss_clock_disagrees(self) -> bool:
        """The last three or more GNSS fixes were dropped for stamps off the IMU's."""
        return self._mismatch_run >= 3

    def not_aligned_reason(self) -> str | None:
        """Why the engine is not tracking, in words with numbers (None while tracking)."""
        if self.state in (TRACKING, DEAD_RECKONING):
            return None
        c = self.counters
        since = ""
        if self.time_jumps:
            since = f" since the reset at stamp {self.time_jumps[-1]['to_s']:.3f} s"
        elapsed = ((self._newest_raw - self._imu_first) / NS
                   if self._newest_raw is not None and self._imu_first is not None else 0.0)
        head = f"not aligned after {elapsed:.1f} s of IMU{since}: "
        period = self.gnss_period_s()
        rate = f" at {1.0 / period:.1f} Hz GNSS" if math.isfinite(period) and period > 0 else ""
        if self._newest_raw is None:
            return head + "no IMU sample" + (f" ({c.gnss} GNSS fixes received)" if c.gnss else "")
        if c.gnss == 0:
            return head + "no GNSS fix received"
        if self._mismatch_run > 0:
            return head + (f"the GNSS stamps are {abs(self._mismatch_s):.3f} s "
                           f"{'ahead of' if self._mismatch_s > 0 else 'behind'} the IMU's (limit "
                           f"live.reorder_buffer_s {self.cfg.live.reorder_buffer_s:g} s); "
                           f"{c.gnss_clock_mismatch + c.gnss_late} fixes dropped")
        if self.frame is None:
            return head + (f"none of {c.gnss} GNSS fixes is fixed (status >= gnss.fixed.min_status and sigma "
                           "<= gnss.fixed.max_sigma_h) to place the map origin; set frame.origin_lla")
        if c.gnss_low_quality >= c.gnss and self.state == WAITING:
            return head + f"none of {c.gnss} GNSS fixes is usable (single or no fix)"
        n = len(self._align_epochs)
        if not self._align_tried:
            span = (self._align_epochs[-1][0] - self._align_epochs[0][0]) / NS if n else 0.0
            extra = f"; {self._align_no_imu} fixes older than the first IMU sample" if self._align_no_imu else ""
            return head + (f"the alignment window holds {n} usable GNSS epochs over {span:.1f} s{rate} "
                           f"(needs 4 and live.alignment.min_s {self.cfg.live.alignment.min_s:g} s{extra})")
        return head + self.align_status

    def gnss_period_s(self) -> float:
        """Median interval of the recent usable GNSS epochs (s; nan before two)."""
        if not self._gnss_intervals:
            return float("nan")
        return float(np.median(np.fromiter(self._gnss_intervals, dtype=float))) / NS

    def outage_ns(self) -> int:
        """Time without accepted GNSS after which the state is dead reckoning: live.gnss.outage_s,
        and at least 2.5 GNSS periods (a 1 Hz receiver is not in an outage between epochs)."""
        period = self.gnss_period_s()
        base = self.cfg.live.gnss.outage_s
        return int(max(base, 2.5 * period if math.isfinite(period) else 0.0) * NS)

    def smoother_size(self) -> tuple[int, int]:
        """(factor slots, values) held by the smoother now (0, 0) before it starts."""
        if self._smoother is None:
            return 0, 0
        return int(self._smoother.getFactors().size()), int(self._smoother.calculateEstimate().size())

    def health(self) -> dict[str, Any]:
        """A flat summary for /diagnostics and replay reports."""
        slots, values = self.smoother_size()
        h: dict[str, Any] = {"state": self.state, "factor_slots": slots, "values": values}
        h.update(self.counters.__dict__)
        if self._last_pose is not None and self._newest_raw is not None:
            cov = self._last_pose.cov
            h["sigma_position_m"] = float(math.sqrt(max(cov[0, 0] + cov[1, 1] + cov[2, 2], 0.0)))
            h["sigma_heading_deg"] = math.degrees(math.sqrt(max(cov[5, 5], 0.0)))
            newest_phys = self._newest_raw - self._delay_ns
            h["gnss_age_s"] = (newest_phys - self._last_gnss_ns) / NS if self._last_gnss_ns else float("inf")
        h["imu_delay_s"] = self.delay_s
        h["gyro_z_scale"] = float((1.0 + self._s_hat) / self._gyro_inv_scale[2])
        h["gyro_z_scale_sigma_ppm"] = float(math.sqrt(max(self._s_var, 0.0)) * 1e6)
        h["l_gnss"] = [round(float(x), 4) for x in self.l_imu_gnss]
        h["l_gnss_sigma_m"] = float(math.sqrt(max(np.trace(self._l_var) / 3.0, 0.0)))
        h["timing_reversals"] = self.timing.n_reversals if self.timing else 0
        h["alignment"] = self.not_aligned_reason() or self.align_status
        h["aligning_s"] = (0.0 if self.state in (TRACKING, DEAD_RECKONING) or self._newest_raw is None
                           or self._imu_first is None else (self._newest_raw - self._imu_first) / NS)
        h["gnss_period_s"] = self.gnss_period_s()
        recent = list(self.keyframe_log)[-200:]
        if recent:
            h["update_ms_p99"] = float(np.percentile([r.duration_s for r in recent], 99) * 1e3)
        return h

    def drain_keyframe_log(self) -> list[KeyframeRecord]:
        out = list(self.keyframe_log)
        self.keyframe_log.clear()
        return out

    # ------------------------------------------------------------------ IMU handling

    def _bound_store_before_tracking(self, newest_raw: int) -> None:
        """Without GNSS (waiting) or with an alignment window that stopped growing, keep
        only the last live.alignment.max_s of IMU: memory stays bounded whatever the input."""
        keep_ns = int((self.cfg.live.alignment.max_s + 1.0) * NS)
        cut = newest_raw - keep_ns
        if self._align_pim is not None and self._align_epochs and self._align_epochs[0][0] + self._delay_ns < cut:
            self._reset_alignment(None)  # the window would lose its start: begin a new one
        self._store.prune_before(cut)

    def _late_imu(self, t_ns: int, g: np.ndarray, a: np.ndarray) -> None:
        c = self.counters
        if t_ns == self._newest_raw:
            c.imu_duplicate += 1
            return None
        tp = t_ns - self._delay_ns
        floor = self._kf.t_ns if self._kf is not None else (
            self._align_t if self.state == ALIGNING and self._align_pim is not None else -(2**62))
        if tp <= floor or t_ns <= self._store.floor:
            c.imu_late += 1
            return None
        if not self._store.insert(t_ns, g, a):
            c.imu_duplicate += 1
            return None
        c.imu_out_of_order += 1
        if self.state in (TRACKING, DEAD_RECKONING):
            self._rebuild_fast()
        return None

    def _corrected(self, idx: slice | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, g, a = self._store.view()
        return t[idx] - self._delay_ns, g[idx] * self._gyro_inv_scale, a[idx]

    def _integrate(self, pim: Any, t0: int, t1: int, inv_scale: np.ndarray | None = None) -> float:
        """Integrate corrected IMU over physical [t0, t1] ns into ``pim`` (trapezoid rule).

        ``inv_scale`` (3,) multiplies the gyro (default: the fixed prior correction).
        Returns the mean corrected gyro z rate (rad/s) over the interval.
        """
        if t1 <= t0:
            return 0.0
        inv = self._gyro_inv_scale if inv_scale is None else inv_scale
        traw, graw, araw = self._store.view()
        tp = traw - self._delay_ns
        n = tp.shape[0]
        i0 = int(np.searchsorted(tp, t0, side="right"))
        i1 = int(np.searchsorted(tp, t1, side="left"))
        knots = np.concatenate([[t0], tp[i0:i1], [t1]]).astype(np.int64)
        lo = max(i0 - 1, 0)
        hi = min(i1 + 1, n)
        ts = tp[lo:hi].astype(float)
        gs = graw[lo:hi] * inv
        acs = araw[lo:hi]
        kf = knots.astype(float)
        if ts.shape[0] == 1:
            gk = np.repeat(gs, kf.shape[0], axis=0)
            ak = np.repeat(acs, kf.shape[0], axis=0)
        else:
            gk = np.stack([np.interp(kf, ts, gs[:, j]) for j in range(3)], axis=1)
            ak = np.stack([np.interp(kf, ts, acs[:, j]) for j in range(3)], axis=1)
        gm = 0.5 * (gk[1:] + gk[:-1])
        dts = np.diff(knots) / NS
        am = _trapezoid_accel(ak[:-1], ak[1:], gm * dts[:, None])
        integrate = pim.integrateMeasurement
        for j in range(dts.shape[0]):
            if dts[j] > 0:
                integrate(am[j], gm[j], float(dts[j]))
        total = float(dts.sum())
        return float(np.dot(gm[:, 2], dts) / total) if total > 0 else 0.0

    def _measurement_at(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        traw, graw, araw = self._store.view()
        tp = (traw - self._delay_ns).astype(float)
        gs = graw * self._fast_inv_scale
        if tp.shape[0] == 1:
            return araw[0].copy(), gs[0].copy()
        return (np.array([np.interp(t, tp, araw[:, j]) for j in range(3)]),
                np.array([np.interp(t, tp, gs[:, j]) for j in range(3)]))

    def _params(self, p_map: np.ndarray) -> Any:
        """Preintegration parameters with the local gravity vector (cached on a 100 m grid)."""
        key = tuple(int(round(x / 100.0)) for x in p_map)
        prm = self._params_cache.get(key)  # type: ignore[arg-type]
        if prm is None:
            gtsam = self._gtsam
            g = gravity_enu(np.asarray(p_map, dtype=float)[None], self.frame.origin_lla)[0]  # type: ignore[union-attr]
            prm = gtsam.PreintegrationCombinedParams(g)
            prm.setAccelerometerCovariance(self._acc_cov)
            prm.setGyroscopeCovariance(self._gyr_cov)
            prm.setIntegrationCovariance(1e-8 * np.eye(3))
            prm.setBiasAccCovariance(self._bacc_cov)
            prm.setBiasOmegaCovariance(self._bgyr_cov)
            prm.setOmegaCoriolis(self._w_ie)
            if len(self._params_cache) > 256:
                self._params_cache.clear()
            self._params_cache[key] = prm  # type: ignore[index]
        return prm

    def _rebuild_fast(self) -> None:
        """Re-integrate the output propagation from the last keyframe through all stored samples."""
        kf = self._kf
        assert kf is not None
        self._fast_pim = self._gtsam.PreintegratedCombinedMeasurements(self._params(kf.pose.translation()), kf.bias)
        self._fast_inv_scale = self._gyro_inv_scale * np.array([1.0, 1.0, 1.0 / (1.0 + self._s_hat)])
        newest = self._store.last_t() - self._delay_ns
        if newest > kf.t_ns:
            self._integrate(self._fast_pim, kf.t_ns, newest, self._fast_inv_scale)
            self._fast_t = newest
        else:
            self._fast_t = kf.t_ns
        self._fast_acc, self._fast_gyr = self._measurement_at(self._fast_t)
        self._last_pose = self._make_pose()

    def _make_pose(self) -> LivePose:
        kf = self._kf
        assert kf is not None
        pim = self._fast_pim
        nav = pim.predict(kf.nav, kf.bias)
        p = nav.position()
        R_t = nav.attitude()
        q = R_t.toQuaternion().coeffs()
        omega = self._fast_gyr - kf.bias.gyroscope()
        pose = LivePose(
            self._fast_t, p, q, nav.velocity(), omega, self.state,
            (kf.R, R_t.matrix(), pim.deltaPij(), pim.deltaTij(), kf.cov_pose, kf.cov_vel, pim.preintMeasCov()),
        )
        self._last_pose = pose
        return pose

    # ------------------------------------------------------------------ the event loop

    def _advance(self) -> None:
        """Release buffered GNSS epochs and create keyframes up to the watermark."""
        if self._newest_raw is None or self.frame is None:
            return
        wm = self._newest_raw - self._delay_ns - self._reorder_ns
        if self.state == ALIGNING:
            self._advance_alignment(wm)
            if self.state != TRACKING:
                return
        if self._kf is None:
            return
        heap = self._gnss_heap
        period = self._kf_period_ns
        while True:
            kf_t = self._kf.t_ns
            while heap and heap[0][0] <= kf_t:
                heapq.heappop(heap)
                self.counters.gnss_late += 1
            if heap and heap[0][0] <= wm:
                t_g = heap[0][0]
                if t_g - kf_t < period // 2:
                    heapq.heappop(heap)
                    self.counters.gnss_skipped += 1
                    continue
                if t_g <= kf_t + (3 * period) // 2:
                    item = heapq.heappop(heap)
                    self._keyframe(t_g, item)
                    continue
            if wm >= kf_t + (3 * period) // 2:
                self._keyframe(kf_t + period, None)
                continue
            break
        if self.state == TRACKING or self.state == DEAD_RECKONING:
            newest_phys = self._newest_raw - self._delay_ns
            last = self._last_gnss_ns if self._last_gnss_ns is not None else self._kf.t_ns
            self.state = DEAD_RECKONING if newest_phys - last > self.outage_ns() else TRACKING

    # ------------------------------------------------------------------ alignment

    def _align_params(self) -> Any:
        """Gravity-free preintegration parameters of the alignment window (no Coriolis): its
        predictions from the identity are the bias-corrected deltas themselves."""
        prm = getattr(self, "_align_prm", None)
        if prm is None:
            gtsam = self._gtsam
            prm = gtsam.PreintegrationCombinedParams(np.zeros(3))
            prm.setAccelerometerCovariance(self._acc_cov)
            prm.setGyroscopeCovariance(self._gyr_cov)
            prm.setIntegrationCovariance(1e-8 * np.eye(3))
            prm.setBiasAccCovariance(self._bacc_cov)
            prm.setBiasOmegaCovariance(self._bgyr_cov)
            self._align_prm = prm
        return prm

    def _reset_alignment(self, first: tuple[int, np.ndarray, float, np.ndarray] | None) -> None:
        """Start the alignment window at the epoch ``first`` (None: no window)."""
        if first is None:
            self._align_pim = None
            self._align_epochs, self._align_snaps = [], []
            return
        gtsam = self._gtsam
        self._align_pim = gtsam.PreintegratedCombinedMeasurements(self._align_params(), gtsam.imuBias.ConstantBias())
        if not hasattr(self, "_align_theta"):
            self._align_theta = np.zeros(7)  # linearization point of the window's IMU errors
        self._align_t = first[0]
        self._align_epochs = [first]  # type: ignore[list-item]
        z = np.zeros((3, 7))
        self._align_snaps = [(np.zeros(3), np.eye(3), z, z)]
        self._align_acc = (np.eye(3), np.zeros(3), np.zeros(3), z, z, z)  # R, v, p, A, V, P
        self._store.prune_before(first[0] + self._delay_ns)

    def _advance_alignment(self, wm: int) -> None:
        heap = self._gnss_heap
        live = self.cfg.live
        while heap and heap[0][0] <= wm:
            t_g, _, enu, cov, _q = heapq.heappop(heap)
            traw = self._store.view()[0]
            if traw.shape[0] == 0 or traw[0] - self._delay_ns > t_g:
                self._align_no_imu += 1
                continue  # no IMU before this epoch
            sigma = float(math.sqrt(max(np.trace(cov) / 3.0, 1e-8)))
            if self._align_pim is None:
                self._reset_alignment((t_g, enu, sigma, cov))
                continue
            self._align_step(t_g)
            self._align_epochs.append((t_g, enu, sigma, cov))  # type: ignore[arg-type]
            span = t_g - self._align_epochs[0][0]
            if span >= live.alignment.min_s * NS and len(self._align_epochs) >= 4 and t_g - self._align_last_try >= NS // 2:
                self._align_last_try = t_g
                if self._try_align():
                    return
            if span > live.alignment.max_s * NS:
                self._slide_alignment()

    def _slide_alignment(self) -> None:
        """Drop the older half of the window and re-integrate from the new first epoch."""
        keep = self._align_epochs[len(self._align_epochs) // 2:]
        self._reset_alignment(keep[0])  # type: ignore[arg-type]
        for ep in keep[1:]:
            self._align_step(ep[0])
            self._align_epochs.append(ep)

    def _align_step(self, t_g: int) -> None:
        """Extend the alignment preintegration to t_g and snapshot (dP, dR) since the window
        start, with their Jacobians w.r.t. theta = (accelerometer bias, gyro bias, gyro-z scale).

        GTSAM's tangent-space preintegration degrades once the integrated rotation nears pi
        (measured: 15 deg error after 3 s of head rotation), so each epoch interval is
        preintegrated on its own and composed (:meth:`_compose`)."""
        th = self._align_theta
        self._align_acc = self._compose(self._align_acc, self._interval(self._align_pim, self._align_t, t_g, th[0:6],
                                                                        self._theta_inv_scale(th)))
        self._align_t = t_g
        R, v, p, A, V, P = self._align_acc
        self._align_snaps.append((p, R, P, A))

    def _interval(self, pim: Any, t_a: int, t_b: int, bias_hat: np.ndarray | None = None,
                  inv_scale: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
        """Preintegrate [t_a, t_b] from scratch with the bias estimate ``bias_hat`` (6,) and
        gyro correction ``inv_scale``: (dR, dv, dp, dt, J_R, J_v, J_p), the J (3, 7) w.r.t.
        theta.  The bias Jacobians come from GTSAM's first-order bias correction (predictions
        with perturbed biases); a scale error s acts as a gyro-z bias s * (mean rate)."""
        gtsam = self._gtsam
        b0 = np.zeros(6) if bias_hat is None else np.asarray(bias_hat, dtype=float)
        pim.resetIntegrationAndSetBias(gtsam.imuBias.ConstantBias(b0[0:3], b0[3:6]))
        w_z = self._integrate(pim, t_a, t_b, inv_scale)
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
    def _compose(acc: tuple[np.ndarray, ...], iv: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        """Window deltas (R, v, p) and their theta Jacobians (A rotation right, V, P) extended
        by an interval: dR_0j = dR_0c dR_cj, dv_0j = dv_0c + dR_0c dv_cj,
        dp_0j = dp_0c + dv_0c t_cj + dR_0c dp_cj; A' = dR_cj^T A + J_R,
        V' = V - dR_0c [dv_cj]x A + dR_0c J_v, P' = P + V t_cj - dR_0c [dp_cj]x A + dR_0c J_p."""
        R, v, p, A, V, P = acc
        dRi, dvi, dpi, dt, JR, Jv, Jp = iv
        p_new = p + v * dt + R @ dpi
        P = P + V * dt - R @ _skew3(dpi) @ A + R @ Jp
        v_new = v + R @ dvi
        V = V - R @ _skew3(dvi) @ A + R @ Jv
        A = dRi.T @ A + JR
        return R @ dRi, v_new, p_new, A, V, P

    def _theta_inv_scale(self, theta: np.ndarray) -> np.ndarray:
        return self._gyro_inv_scale * np.array([1.0, 1.0, 1.0 / (1.0 + float(theta[6]))])

    def _reintegrate_window(self, theta: np.ndarray) -> None:
        """Re-integrate the alignment window with the IMU errors theta (7,) removed: the new
        linearization point of its first-order Jacobians (kept for the epochs to come)."""
        eps = self._align_epochs
        self._align_theta = np.asarray(theta, dtype=float).copy()
        inv = self._theta_inv_scale(theta)
        z = np.zeros((3, 7))
        acc: tuple[np.ndarray, ...] = (np.eye(3), np.zeros(3), np.zeros(3), z, z, z)
        snaps = [(np.zeros(3), np.eye(3), z, z)]
        pim = self._align_pim
        for a, b in zip(eps[:-1], eps[1:]):
            acc = self._compose(acc, self._interval(pim, a[0], b[0], theta[0:6], inv))
            snaps.append((acc[2], acc[0], acc[5], acc[3]))
        self._align_acc = acc
        self._align_snaps = snaps  # type: ignore[assignment]

    def _imu_error_sigmas(self) -> np.ndarray:
        """Prior 1-sigma of theta = (accelerometer bias (3) m/s^2, gyro bias (3) rad/s, gyro-z
        scale error): the configured turn-on bias and scale sigmas."""
        return np.concatenate([self._bias_prior_sigma, [self._scale_sigma]])

    def _try_align(self) -> bool:
        live = self.cfg.live
        eps = self._align_epochs
        t0 = eps[0][0]
        t = np.array([(e[0] - t0) / NS for e in eps])
        ant = np.array([e[1] for e in eps])
        sig = np.array([e[2] for e in eps])
        g = gravity_enu(ant[:1], self.frame.origin_lla)[0]  # type: ignore[union-attr]
        prior = self._imu_error_sigmas()

        def fit() -> tuple[AlignmentResult, np.ndarray, np.ndarray]:
            sn = self._align_snaps
            dP, dR = np.array([x[0] for x in sn]), np.array([x[1] for x in sn])
            Pt, At = np.array([x[2] for x in sn]), np.array([x[3] for x in sn])
            return (align_with_imu_errors(t, ant, sig, dP, dR, Pt, At, prior, self.l_imu_gnss, g,
                                          theta_hat=self._align_theta), dR, At)

        res, dR, At = fit()
        self.counters.alignment_attempts += 1
        self._align_tried = True
        limit = live.alignment.max_heading_sigma_deg
        # relinearize about the estimated IMU errors when they turn the window noticeably away
        # from the linearization point (a gyro bias of 0.5 deg/s over 18 s: 9 deg, and the
        # composed Jacobians are first order); the new point is kept for the epochs to come
        for _ in range(3):
            assert res.theta is not None
            d = res.theta - self._align_theta
            if float(np.linalg.norm(d[3:6]) * t[-1] + abs(d[6]) * math.pi) < 2e-3:
                break
            self._reintegrate_window(res.theta)
            res, dR, At = fit()
        # the heading at the window's end, where the output starts, carries the gyro errors too
        J_end = np.zeros((3, 16))
        J_end[:, 0:3] = np.eye(3)
        J_end[:, 9:16] = res.R_map_imu @ dR[-1] @ At[-1]
        cov_end = J_end @ res.cov_full @ J_end.T
        heading = math.degrees(max(res.heading_sigma_rad, math.sqrt(max(cov_end[2, 2], 0.0))))
        rate = (len(eps) - 1) / t[-1] if t[-1] > 0 else 0.0
        window = f"{t[-1]:.1f} s window of {len(eps)} GNSS epochs ({rate:.1f} Hz)"
        if res.variance_factor > 25.0:
            self.align_status = (
                f"the antenna track does not fit the IMU: variance factor {res.variance_factor:.0f} above 25 "
                f"(residual {res.residual_rms:.3f} m) over a {window}; check extrinsics.l_gnss, the IMU noise "
                "and bias settings, and the GNSS covariances")
            return False
        if heading > limit:
            self.align_status = (f"heading sigma {heading:.1f} deg above the {limit:g} deg limit "
                                 f"(live.alignment.max_heading_sigma_deg) over a {window}")
            return False
        self.alignment = res
        self.align_status = f"aligned: heading sigma {heading:.2f} deg over a {window}"
        self.counters.alignments += 1
        R0 = res.R_map_imu
        theta = res.theta if res.theta is not None else np.zeros(7)
        gtsam = self._gtsam
        pose = gtsam.Pose3(gtsam.Rot3(R0), res.p_map_imu)
        # the fit's joint covariance (rot map, c, v0, theta) -> (rot body, trans body, vel, bias, s)
        cf = res.cov_full
        T = np.zeros((16, 16))
        T[0:3, 0:3] = R0.T
        T[3:6, 3:6] = R0.T
        T[3:6, 0:3] = R0.T @ _skew3(R0 @ self.l_imu_gnss)
        T[6:9, 6:9] = np.eye(3)
        T[9:16, 9:16] = np.eye(7)
        cov16 = T @ cf @ T.T
        bias = gtsam.imuBias.ConstantBias(theta[0:3], theta[3:6])
        cov16[3:9, 3:9] += 1e-4 * np.eye(6)
        cov = np.zeros((self._dim, self._dim))
        cov[0:16, 0:16] = 0.5 * (cov16 + cov16.T)
        if self._est_lever:
            cov[16:19, 16:19] = self._l_var
        self._start_smoother(t0, pose, res.v_map, bias, float(theta[6]), cov)
        # the window's later epochs go back to the buffer: the normal loop catches up on them
        for e in eps[1:]:
            heapq.heappush(self._gnss_heap, (e[0], self._gnss_seq, e[1], e[3], FIXED))  # type: ignore[misc]
            self._gnss_seq += 1
        self._last_gnss_ns = t0
        self._reset_alignment(None)
        self.state = TRACKING
        self._advance()
        return True

    # ------------------------------------------------------------------ the smoother

    def _rel_s(self, t_ns: int) -> float:
        return (t_ns - (self._epoch_ns or 0)) / NS

    def _new_smoother(self) -> Any:
        gtsam = self._gtsam
        prm = gtsam.ISAM2Params()
        prm.setRelinearizeThreshold(0.01)
        prm.relinearizeSkip = 1
        prm.findUnusedFactorSlots = True  # keeps the factor graph bounded (see module doc)
        # Cholesky throws "indeterminant system" after ~20 s without GNSS (the bias random
        # walk is 1e-10 of the growing pose variance); QR on the square-root system does not
        prm.setFactorization("QR")
        return gtsam.IncrementalFixedLagSmoother(self.cfg.live.lag_s, prm)

    def _start_smoother(self, t_ns: int, pose: Any, vel: np.ndarray, bias: Any, scale: float,
                        cov: np.ndarray, index: int | None = None) -> None:
        """A new smoother whose first keyframe ``index`` at t_ns has the joint prior N(state, cov).

        cov (16 or 19 square): Pose3 tangent (rot, trans body), velocity (map), bias (acc,
        gyro), s, and the lever arm l_gnss (imu axes) when it is estimated.
        """
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        k = 0 if index is None else index
        self._smoother = self._new_smoother()
        extra = [(S(0), np.array([float(scale)]))]
        if self._est_lever:
            extra.append((L(0), self.l_imu_gnss.copy()))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(joint_prior_factor((X(k), V(k), B(k)), pose, vel, bias, extra, cov))
        values = gtsam.Values()
        values.insert(X(k), pose)
        values.insert(V(k), np.asarray(vel, dtype=float))
        values.insert(B(k), bias)
        ts = self._rel_s(t_ns)
        stamps = {X(k): ts, V(k): ts, B(k): ts}
        for key, val in extra:
            values.insert(key, val)
            stamps[key] = ts
        self._smoother.update(graph, values, stamps)
        self._kf_since_restart = 0
        self._s_hat = float(scale)
        self._s_var = float(cov[15, 15])
        if self._est_lever:
            self._l_var = cov[16:19, 16:19].copy()
        self._set_keyframe(k, t_ns, pose, np.asarray(vel, dtype=float), bias, cov[0:6, 0:6], cov[6:9, 6:9])
        self._rebuild_fast()

    def _set_keyframe(self, k: int, t_ns: int, pose: Any, vel: np.ndarray, bias: Any,
                      cov_pose: np.ndarray, cov_vel: np.ndarray) -> None:
        gtsam = self._gtsam
        self._kf = _Keyframe(k, t_ns, pose, vel, bias, cov_pose, cov_vel,
                             nav=gtsam.NavState(pose, vel), R=pose.rotation().matrix())
        self._store.prune_before(t_ns + self._delay_ns)

    def _joint_marginal(self) -> np.ndarray:
        """Joint covariance of the newest (X, V, B), S (and L), from the smoother's factor graph."""
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        kf = self._kf
        assert kf is not None
        keys = [X(kf.index), V(kf.index), B(kf.index), S(0)] + ([L(0)] if self._est_lever else [])
        off = np.cumsum([0, 6, 3, 6, 1] + ([3] if self._est_lever else []))
        try:
            graph = gtsam.NonlinearFactorGraph()
            factors = self._smoother.getFactors()
            for i in range(factors.size()):
                f = factors.at(i)
                if f is not None:
                    graph.add(f)
            marg = gtsam.Marginals(graph, self._smoother.calculateEstimate())
            jm = marg.jointMarginalCovariance(gtsam.KeyVector(keys))
            cov = np.zeros((self._dim, self._dim))
            for a, ka in enumerate(keys):
                for b, kb in enumerate(keys):
                    cov[off[a]:off[a + 1], off[b]:off[b + 1]] = jm.at(ka, kb)
            return cov
        except RuntimeError:
            cov = np.zeros((self._dim, self._dim))
            cov[0:6, 0:6] = kf.cov_pose
            cov[6:9, 6:9] = kf.cov_vel
            cov[9:15, 9:15] = self._smoother.marginalCovariance(B(kf.index))
            cov[15, 15] = self._s_var
            if self._est_lever:
                cov[16:19, 16:19] = self._l_var
            return cov

    def _restart(self, inflate: np.ndarray | None = None, pose: Any = None) -> None:
        """New smoother from the joint marginal of the newest keyframe (+ ``inflate``).

        ``pose`` replaces the keyframe's pose estimate (a timing correction)."""
        kf = self._kf
        assert kf is not None
        cov = self._joint_marginal()
        if inflate is not None:
            cov = cov + inflate
        self.counters.restarts += 1
        self._start_smoother(kf.t_ns, kf.pose if pose is None else pose, kf.vel, kf.bias, self._s_hat, cov,
                             index=kf.index)

    def _apply_timing(self, est: TimingEstimate) -> None:
        """Switch to a new IMU delay; restart with the attitude advanced by omega * (new - old delay).

        Integrated with a delay too small by d, the attitude at (physical) t is about the true
        one at t - d: R_true(t) ~= R_est(t) Exp(omega_body d).  Its uncertainty is inflated by
        half the correction (GNSS may already have pulled part of it).
        """
        gtsam = self._gtsam
        old_delay = self._delay_ns
        new_delay = int(round(est.delay_s * NS))
        self._delay_ns = new_delay
        self.timing = est
        self.counters.timing_updates += 1
        if self._kf is None or self._smoother is None:
            return
        d = (new_delay - old_delay) / NS
        omega = np.asarray(self._fast_gyr, dtype=float) - self._kf.bias.gyroscope()
        rot = omega * d
        pose = self._kf.pose.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rot), np.zeros(3)))
        infl = np.zeros((self._dim, self._dim))
        infl[0:3, 0:3] = np.diag((0.5 * rot) ** 2 + (est.delay_sigma_s * np.abs(omega)) ** 2 + 1e-10)
        self._restart(infl, pose=pose)

    def _gnss_gate(self, kf: _Keyframe, pim: Any, pred: Any, enu: np.ndarray, cov_g: np.ndarray) -> float:
        """Innovation chi^2 of an antenna position against the predicted state (3 dof)."""
        R_pred = pred.attitude().matrix()
        P = propagate_pose_cov(kf.R, R_pred, pim.deltaPij(), pim.deltaTij(), kf.cov_pose, kf.cov_vel,
                               pim.preintMeasCov())
        lever = R_pred @ self.l_imu_gnss
        H = np.zeros((3, 6))
        H[:, 0:3] = np.eye(3)
        H[:, 3:6] = -np.array([[0.0, -lever[2], lever[1]], [lever[2], 0.0, -lever[0]], [-lever[1], lever[0], 0.0]])
        S = H @ P @ H.T + cov_g
        r = enu - (pred.position() + lever)
        return float(r @ np.linalg.solve(S, r))

    def _keyframe(self, t_new: int, gnss: tuple[int, int, np.ndarray, np.ndarray, int] | None) -> None:
        """Add keyframe k+1 at physical t_new (with the GNSS epoch if given) and update."""
        from gtsam.symbol_shorthand import B, L, S, V, X

        gtsam = self._gtsam
        kf = self._kf
        assert kf is not None
        wall0 = time.perf_counter()
        cpu0 = time.thread_time()
        k, k1 = kf.index, kf.index + 1
        pim = gtsam.PreintegratedCombinedMeasurements(self._params(kf.pose.translation()), kf.bias)
        w_z = self._integrate(pim, kf.t_ns, t_new)
        # predict with the current scale estimate folded into the bias
        shift = np.zeros(6)
        shift[5] = self._s_hat * w_z
        b_eff = _bias(kf.bias.vector() + shift)
        pred = pim.predict(kf.nav, b_eff)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(scaled_imu_factor((X(k), V(k), X(k1), V(k1), B(k), B(k1), S(0)), pim, w_z))
        if self._nhc:
            nhc = self._motion_constraint(X(k1), V(k1), t_new, pred, kf.bias)
            if nhc is not None:
                graph.add(nhc)
                self.counters.nhc_factors += 1
        nis = float("nan")
        used = False
        if gnss is not None:
            t_g, _, enu, cov_g, _q = gnss
            nis = self._gnss_gate(kf, pim, pred, enu, cov_g)
            gate = self.cfg.live.gnss.gate_chi2
            if nis <= gate:
                used = True
                self._reject_since_ns = None
            else:
                if self._reject_since_ns is None:
                    self._reject_since_ns = t_g
                if t_g - self._reject_since_ns >= self.cfg.live.gnss.reset_s * NS:
                    # a long run of rejections: the state is wrong, not the receiver; accept,
                    # inflated so that this epoch sits on the gate
                    cov_g = cov_g * (nis / gate)
                    used = True
                    self.counters.gnss_forced += 1
                    self._reject_since_ns = None
                else:
                    self.counters.gnss_rejected += 1
            if used:
                noise = gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov_g + cov_g.T))
                if self._est_lever:
                    graph.add(gtsam.GPSFactorArmCalib(X(k1), L(0), enu, noise))
                else:
                    graph.add(gtsam.GPSFactorArm(X(k1), enu, self.l_imu_gnss, noise))
                self.counters.gnss_used += 1
                self._last_gnss_ns = t_g
        values = gtsam.Values()
        values.insert(X(k1), pred.pose())
        values.insert(V(k1), pred.velocity())
        values.insert(B(k1), kf.bias)
        ts = self._rel_s(t_new)
        try:
            stamps = {X(k1): ts, V(k1): ts, B(k1): ts, S(0): ts}
            if self._est_lever:
                stamps[L(0)] = ts
            self._smoother.update(graph, values, stamps)
            sm = self._smoother
            pose = sm.calculateEstimatePose3(X(k1))
            vel = sm.calculateEstimateVector(V(k1))
            bias = sm.calculateEstimateConstantBias(B(k1))
            s_hat = float(sm.calculateEstimateVector(S(0))[0])
            l_hat = sm.calculateEstimateVector(L(0)) if self._est_lever else self.l_imu_gnss
            cov_pose = sm.marginalCovariance(X(k1))
            # the velocity marginal only enters the output covariance over < 0.4 s: refresh it
            # every 4th keyframe while GNSS is in use (0.3 ms each), every keyframe without
            cov_vel = sm.marginalCovariance(V(k1)) if (not used or k1 % 4 == 0) else kf.cov_vel
        except RuntimeError:
            # indeterminant system or a marginalization failure: restart from the prediction
            # with its covariance doubled (kept within sane bounds so failures cannot compound)
            self.counters.update_failures += 1
            R_pred = pred.attitude().matrix()
            P = propagate_pose_cov(kf.R, R_pred, pim.deltaPij(), pim.deltaTij(),
                                   kf.cov_pose, kf.cov_vel, pim.preintMeasCov())
            cov = np.zeros((self._dim, self._dim))
            cov[0:3, 0:3] = _bounded(R_pred.T @ P[3:6, 3:6] @ R_pred * 2.0, 1e-8, 0.1)
            cov[3:6, 3:6] = _bounded(R_pred.T @ P[0:3, 0:3] @ R_pred * 2.0, 1e-6, 1e4)
            cov[6:9, 6:9] = _bounded(kf.cov_vel * 2.0, 1e-4, 100.0)
            cov[9:15, 9:15] = np.diag(self._bias_prior_sigma**2) * 0.25
            cov[15, 15] = min(max(self._s_var * 2.0, 1e-10), self._scale_sigma**2)
            if self._est_lever:
                cov[16:19, 16:19] = _bounded(self._l_var * 2.0, 1e-8, self.cfg.extrinsics.l_gnss_sigma**2)
            self._start_smoother(t_new, pred.pose(), pred.velocity(), kf.bias, self._s_hat, cov, index=k1)
            self.counters.keyframes += 1
            self.keyframe_log.append(KeyframeRecord(t_new, time.perf_counter() - wall0, used, nis,
                                                    time.thread_time() - cpu0))
            return
        self._s_hat = s_hat
        self.l_imu_gnss = np.asarray(l_hat, dtype=float)
        self._set_keyframe(k1, t_new, pose, vel, bias, cov_pose, cov_vel)
        self.counters.keyframes += 1
        self._kf_since_restart += 1
        live = self.cfg.live
        if self._kf_since_restart % 16 == 0:
            try:
                self._s_var = float(sm.marginalCovariance(S(0))[0, 0])
                if self._est_lever:
                    self._l_var = sm.marginalCovariance(L(0))
            except RuntimeError:
                self.counters.update_failures += 1
        if self._timing_pending is not None:
            est, self._timing_pending = self._timing_pending, None
            if self._timing_differs(est):
                self._apply_timing(est)
            else:
                self.timing = est
        elif (live.restart_keyframes > 0 and self._kf_since_restart >= live.restart_keyframes) or (
            self._kf_since_restart % 64 == 0 and self._smoother.getFactors().size() > live.max_factor_slots
        ):
            self._restart()
        self._rebuild_fast()
        self.keyframe_log.append(KeyframeRecord(t_new, time.perf_counter() - wall0, used, nis,
                                                time.thread_time() - cpu0))

    def _motion_constraint(self, kx: int, kv: int, t_ns: int, pred: Any, bias: Any) -> Any:
        """The NHC factor of the keyframe at physical t_ns (see the module doc), or None when
        the encoder angle is unknown or the predicted speed is below live.nhc.min_speed_mps."""
        v = pred.velocity()
        if float(v @ v) < self._nhc_min_speed2:
            return None
        enc = self._encoder_rate_at(t_ns)
        if enc is None:
            return None
        ang, theta_dot = enc
        a = ang + self._encoder_offset
        c, s = math.cos(a), math.sin(a)
        R_bi = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        traw, graw, _ = self._store.view()
        if traw.shape[0] < 2:
            return None
        j = min(max(int(np.searchsorted(traw, t_ns + self._delay_ns)), 1), traw.shape[0] - 1)
        w = (t_ns + self._delay_ns - traw[j - 1]) / max(int(traw[j] - traw[j - 1]), 1)
        gyro = (graw[j - 1] + w * (graw[j] - graw[j - 1])) * self._fast_inv_scale  # at t_ns, linear
        R = pred.attitude().matrix()
        omega = gyro - bias.gyroscope() - R.T @ self._w_ie  # imu w.r.t. map, imu axes
        omega_b = R_bi @ omega
        omega_b[2] -= theta_dot  # base w.r.t. map, base axes
        u = _cross3(omega_b, self._nhc_point) - R_bi @ _cross3(omega, self._l_base_imu)
        return velocity_constraint_factor((kx, kv), R_bi, u, (1, 2), self._nhc_sigmas)

    def _timing_differs(self, est: TimingEstimate) -> bool:
        return abs(est.delay_s - self.delay_s) > max(3.0 * est.delay_sigma_s, 5e-5)
