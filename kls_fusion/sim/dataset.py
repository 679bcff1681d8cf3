"""Dataset writer: simulate a kinematic laser scanning run into a rosbag2 with exact truth.

``simulate(settings, out_dir)`` writes::

    out_dir/bag/            rosbag2 (MCAP): /imu/data, /gnss/fix, /scanner/frame_angle, /scanner/points
                            (the automotive platform: /imu/data and /gnss/fix only)
    out_dir/config.yaml     kls_fusion parameters ready for ``kls-fusion process`` (NOMINAL calibration
                            and datasheet noise in every variant)
    out_dir/truth/          trajectory.tum (imu, physical time), base_trajectory.tum, calibration.yaml,
                            biases.npz, frame_angle.npz, gnss.npz, scene.ply, scene_labels.npz,
                            reference.laz (static TLS-like scans), settings.yaml, [points.npz]
                            (no frame_angle / scene / reference files without a head or scanner)

``SimSettings.variant`` (:mod:`kls_fusion.sim.variants`): ``nominal`` (the default) or
``random`` / ``random-tilt``: mounts, IMU delay, scale factors, noise level and GNSS error
model drawn per seed; truth/calibration.yaml ``variant`` records what was drawn.

Truth files (absolute ns stamps ``t_ns``; ENU metres in the map frame at ``site_origin_lla``):

* ``trajectory.tum`` / ``base_trajectory.tum``: imu / base_link poses at 200 Hz, physical time.
* ``calibration.yaml``: ``extrinsics`` (the true l_gnss, l_scanner, M_scanner and its rpy,
  ``scanner_axes`` the nominal axis permutation, ``boresight_error_deg`` the rotation vector of
  scanner_axes^T M_scanner in scanner axes, l_base_imu, ``imu_axis_tilt_deg`` / ``R_head_imu``),
  ``nominal_extrinsics`` (what config.yaml says), ``imu`` (delay, scale factors ppm, turn-on
  biases, ``noise_factor`` and the datasheet densities next to the data's ``allan`` values),
  ``variant`` (everything the variant drew), ``gnss`` (``model`` and its parameters: sigmas,
  correlated fraction, ``tau_s``, ``multipath_bursts`` [start s, length s, sigma_h m],
  float / outage periods, float status), ``head``, ``scanner``, ``trajectory`` (stops, potholes
  [front-wheel time s, peak acceleration m/s^2, duration s, side]).
* ``biases.npz``: t_ns, gyro_bias (k, 3) rad/s, accel_bias (k, 3) m/s^2 (piecewise linear in
  physical time, turn-on bias included), gyro_scale, accel_scale (3,), delay_s.
* ``gnss.npz``: per epoch t_ns, antenna_enu (true), error_enu (measured - true), sigma
  (reported 1-sigma E, N, U), floating, published (False in outages), model (str); for models
  other than rtk also multipath (in a burst) and correlated_enu (the Gauss-Markov part of the
  error).  :mod:`kls_fusion.evaluation.gnss_datum` reads t_ns, error_enu, sigma, floating, published.
* ``frame_angle.npz`` (head angle, rate, acceleration), ``scene.ply`` / ``scene_labels.npz``,
  ``reference.laz``, ``settings.yaml``, ``points.npz`` (per point: triangle, true range).

The bag is written in time chunks (``chunk_s``, default 1 s of log time): trajectory
evaluation, ray casting, message building and writing per chunk, so memory stays bounded
by one chunk.  Random streams are seeded per (seed, purpose, chunk), so a shorter run is an
exact prefix of the full run of the same (platform, seed).

Time: messages carry absolute ROS time ``start_time_ns + t``; internally t is float64
seconds from the start.  IMU stamps are physical sample time + delay; GNSS and encoder
stamps are physical time; a cloud's header stamp is the start of its 1/scan_rate window
and every point has its own time.  Log (receive) times: IMU and encoder = stamp, GNSS =
stamp + latency, clouds = end of the window.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.errors import ConfigError, DataError
from kls_fusion.geometry.so3 import (
    euler_zyx_to_matrix,
    matrix_to_euler_zyx,
    matrix_to_quat,
)
from kls_fusion.geometry.so3 import log as so3_log
from kls_fusion.sim.platforms import (
    BaseTrajectory,
    PlatformSpec,
    build_base_trajectory,
    platform_spec,
)
from kls_fusion.sim.scene import (
    CLASS_ALBEDO,
    RayCaster,
    Scene,
    SceneLayout,
    build_scene,
    scene_layout,
    write_scene,
)
from kls_fusion.sim.sensors import (
    GnssErrors,
    GnssSpec,
    ImuErrors,
    ImuErrorSpec,
    ScannerSpec,
    draw_gnss_errors,
    draw_gnss_model_errors,
    draw_imu_errors,
    intensities,
    pulse_window,
    scanner_directions,
)
from kls_fusion.sim.trajectory import HeadProfile, TruthTrajectory, wrap_angle
from kls_fusion.sim.variants import VARIANTS, Variation, axes_matrix, draw_variation

SITE_ORIGIN_LLA = (48.1, 11.6, 520.0)
START_TIME_NS = 1_718_179_200_000_000_000  # 2024-06-12T08:00:00Z
TOPICS = {
    "imu": ("/imu/data", "sensor_msgs/msg/Imu"),
    "gnss": ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
    "frame_angle": ("/scanner/frame_angle", "sensor_msgs/msg/JointState"),
    "points": ("/scanner/points", "sensor_msgs/msg/PointCloud2"),
}
#: default GNSS events of the full runs (start s, length s); events after ``duration`` are dropped
DEFAULT_OUTAGES = {"car": ((150.0, 30.0),), "bike": ((200.0, 30.0),), "foot": ((120.0, 30.0),),
                   "automotive": ((300.0, 20.0),)}
DEFAULT_FLOATS = {"car": ((250.0, 25.0),), "bike": ((330.0, 25.0),), "foot": ((250.0, 20.0),), "automotive": ()}
# design (nominal) mounting; the truth differs by a few mm / a few hundredths of a degree
NOMINAL_L_GNSS = (0.10, 0.07, 0.32)
NOMINAL_L_SCANNER = (-0.04, 0.03, 0.09)
NOMINAL_R_AXIS_IMU = (0.035, -0.025, 0.0)
# the automotive unit: the IMU under the centre console, the antenna on the roof; no head
AUTOMOTIVE_L_GNSS = (-0.8, 0.0, 1.05)
# an automotive-grade MEMS IMU's datasheet (gyro ARW 0.3 deg/sqrt(h), 10 deg/h instability)
AUTOMOTIVE_IMU = ImuErrorSpec(gyro_noise_density=np.radians(0.3) / 60.0, accel_noise_density=0.1 / 60.0,
                              gyro_bias_instability=np.radians(10.0) / 3600.0, accel_bias_instability=5.0e-4,
                              gyro_turn_on_sigma=5.0e-3, accel_turn_on_sigma=0.05)
AUTOMOTIVE_FIXED_MAX_SIGMA_H = 0.15  # m: the receiver's normal mode reports 5-10 cm
_TIME_CONVENTIONS = ("relative_s", "relative_ns", "absolute_s")


@dataclass(frozen=True)
class SimSettings:
    """Everything that defines a simulated run (all defaults give the platform's full run).

    ``points_per_second`` is the laser pulse (measurement) rate; returns are fewer (sky,
    beyond ``max_range``).  ``outages`` / ``float_periods``: (start s, length s) GNSS
    events, None = the platform defaults.  ``imu_noise=False``: error-free IMU (no noise,
    biases or scale factors; the delay is kept).  ``gnss_noise=False``: error-free GNSS fixes
    (the reported covariances, float status and outages as usual).  ``head_rotation=False``: the head stays
    at its initial angle.  ``save_point_truth``: truth/points.npz with the hit triangle
    and true range of every point (for tests; large for long runs).  ``duration`` None: the
    platform's default (automotive 480 s) or its whole route.  ``imu_rate_hz`` /
    ``gnss_rate_hz`` None: the platform's (400 / 7 Hz; automotive 100 / 1 Hz).

    Variants (:mod:`kls_fusion.sim.variants`): ``variant`` nominal | random | random-tilt;
    ``noise_factor`` (IMU white noise over the datasheet's), ``gnss_model`` (rtk, white,
    gauss_markov, multipath, float, mixed), ``gnss_tau_s``, ``axis_tilt_deg`` (IMU tilt against
    the rotation axis), ``boresight_nominal_deg`` (the design's scanner boresight, e.g. a 90 deg
    axis permutation) and ``imu_delay_s`` override the variant's choice (None: the variant's;
    the nominal delay is 3 ms).

    Stops: ``stops`` N (None: the platform's random traffic stops) scheduled evenly over the run's
    driving time, each ``stop_s`` s long (None: 20 s); the platform stands still (no vibration)
    while the head keeps rotating.  ``truth/calibration.yaml`` lists their start times (``trajectory.stops_s``).
    """

    platform: str = "car"
    duration: float | None = None
    seed: int = 1
    scene_seed: int | None = None
    imu_rate_hz: float | None = None
    gnss_rate_hz: float | None = None
    encoder_rate_hz: float = 100.0
    points_per_second: float = 600_000.0
    line_rate_hz: float = 120.0
    scan_rate_hz: float = 20.0
    head_rotation: bool = True
    rotation_rate_deg_s: float = 150.0
    reversal_period_s: float = 15.0
    reversal_ramp_s: float = 0.8
    imu_delay_s: float | None = None
    imu_noise: bool = True
    gnss_noise: bool = True
    outages: tuple[tuple[float, float], ...] | None = None
    float_periods: tuple[tuple[float, float], ...] | None = None
    float_status: int = 2
    include_encoder_topic: bool = True
    time_convention: str = "relative_s"
    static_start_s: float | None = None
    start_time_ns: int = START_TIME_NS
    chunk_s: float = 1.0
    range_noise: float = 0.005
    max_range: float = 150.0
    reference_cloud: bool = True
    reference_spacing_m: float = 40.0
    reference_step_deg: float = 0.2
    reference_max_range: float = 60.0
    reference_noise: float = 0.002
    write_scene: bool = True
    save_point_truth: bool = False
    tum_rate_hz: float = 200.0
    site_origin_lla: tuple[float, float, float] = SITE_ORIGIN_LLA
    storage: str = "mcap"
    variant: str = "nominal"
    noise_factor: float | None = None
    gnss_model: str | None = None
    gnss_tau_s: float | None = None
    axis_tilt_deg: float | None = None
    encoder_offset_deg: float | None = None
    boresight_nominal_deg: tuple[float, float, float] | None = None
    stops: int | None = None
    stop_s: float | None = None

    def __post_init__(self) -> None:
        spec = platform_spec(self.platform)
        if self.imu_rate_hz is None:
            object.__setattr__(self, "imu_rate_hz", float(spec.imu_rate_hz))
        if self.gnss_rate_hz is None:
            object.__setattr__(self, "gnss_rate_hz", float(spec.gnss_rate_hz))
        if self.variant not in VARIANTS:
            raise ConfigError(f"simulate: variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        if self.time_convention not in _TIME_CONVENTIONS:
            raise ConfigError(f"simulate: time_convention must be one of {', '.join(_TIME_CONVENTIONS)}, "
                              f"got {self.time_convention!r}")
        for name in ("imu_rate_hz", "gnss_rate_hz", "encoder_rate_hz", "points_per_second", "line_rate_hz",
                     "scan_rate_hz", "chunk_s", "tum_rate_hz"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"simulate: {name} must be positive, got {getattr(self, name)!r}")
        if self.stops is not None and (self.stops < 0 or (self.stop_s is not None and not self.stop_s > 0)):
            raise ConfigError(f"simulate: stops must be >= 0 and stop_s positive, got {self.stops!r}, {self.stop_s!r}")
        if self.duration is not None and not self.duration > 0:
            raise ConfigError(f"simulate: duration must be positive, got {self.duration!r}")
        if self.float_status not in (0, 1, 2):
            raise ConfigError(f"simulate: float_status must be 0, 1 or 2, got {self.float_status!r}")
        if self.scan_rate_hz * self.chunk_s != round(self.scan_rate_hz * self.chunk_s):
            raise ConfigError("simulate: chunk_s must hold a whole number of scan windows")


@dataclass(frozen=True, eq=False)
class TrueCalibration:
    """True mounting and sensor parameters of a run (imu axes, metres, rad).

    l_gnss: antenna phase centre in imu axes; l_scanner, M_scanner: x_imu = M_s x_scanner +
    l_s; r_axis_imu: imu origin from the base origin (on the rotation axis) in imu axes
    (config ``extrinsics.l_base_imu``); boresight_rpy_deg: M_s = Rz(y) Ry(p) Rx(r).
    axes: (3, 3) the nominal boresight (an axis permutation; None = identity): the scanner's
    data come in its own axes, M_s = axes Exp(boresight_error), the beams as with the identity.
    boresight_error_deg: (3,) that error's rotation vector in scanner axes (deg).
    """

    l_gnss: np.ndarray
    l_scanner: np.ndarray
    boresight_rpy_deg: np.ndarray
    M_scanner: np.ndarray
    r_axis_imu: np.ndarray
    encoder_offset_deg: float = 0.0
    axes: np.ndarray | None = None
    boresight_error_deg: np.ndarray | None = None


@dataclass(eq=False)
class SimResult:
    """What :func:`simulate` wrote and the objects that generated it."""

    out_dir: Path
    bag_path: Path
    config_path: Path
    truth_dir: Path
    settings: SimSettings
    duration_s: float
    truth: TruthTrajectory
    calibration: TrueCalibration
    nominal: TrueCalibration
    imu_errors: ImuErrors
    gnss_errors: GnssErrors
    scene: Scene | None
    message_counts: dict[str, int] = field(default_factory=dict)
    n_pulses: int = 0
    n_points: int = 0
    n_reference_points: int = 0
    wall_time_s: float = 0.0
    variation: Variation | None = None

    @property
    def points_per_second(self) -> float:
        return self.n_points / self.duration_s if self.duration_s > 0 else 0.0


# ----------------------------------------------------------------------------------- set-up


@functools.lru_cache(maxsize=1)
def cached_scene(seed: int) -> Scene:
    """:func:`build_scene` of ``seed``, kept for the next run of the same scene in this process."""
    return build_scene(seed)


def _rng(seed: int, *tags: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), *tags]))


def draw_calibration(seed: int, variation: Variation | None = None, platform: str = "car"
                     ) -> tuple[TrueCalibration, TrueCalibration]:
    """(true, nominal) calibration of ``seed``.

    Nominal variant: truth = nominal + a few mm, boresight a few 0.01 deg (after the nominal
    axes).  Random variants (``variation.lever_fraction`` > 0): the errors are normal with
    sigma = lever_fraction x the config's prior sigma (``extrinsics.l_gnss_sigma``,
    ``l_scanner_sigma``, ``boresight_sigma_deg``), truncated at 2.5 sigma; the boresight error
    is a right perturbation M_s = axes Exp(err) (the estimator's convention).
    """
    if variation is not None and variation.lever_fraction > 0:
        return _draw_random_calibration(seed, variation, platform)
    true, nominal = _draw_nominal_calibration(seed)
    bore = np.zeros(3) if variation is None else np.asarray(variation.boresight_nominal_deg, dtype=float)
    if platform == "automotive":
        l_g = np.array(AUTOMOTIVE_L_GNSS)
        true = dataclasses.replace(true, l_gnss=l_g + (true.l_gnss - nominal.l_gnss), r_axis_imu=np.zeros(3))
        nominal = dataclasses.replace(nominal, l_gnss=l_g, r_axis_imu=np.zeros(3))
    if np.any(bore != 0.0):
        P = axes_matrix(bore)
        M = P @ true.M_scanner
        err = np.degrees(so3_log(true.M_scanner))
        true = dataclasses.replace(true, M_scanner=M, boresight_rpy_deg=np.degrees(np.array(matrix_to_euler_zyx(M))),
                                   axes=P, boresight_error_deg=err)
        nominal = dataclasses.replace(nominal, M_scanner=P, boresight_rpy_deg=bore.copy(), axes=P,
                                      boresight_error_deg=np.zeros(3))
    return true, nominal


def _draw_random_calibration(seed: int, variation: Variation, platform: str) -> tuple[TrueCalibration, TrueCalibration]:
    from kls_fusion.config import ExtrinsicsConfig
    from kls_fusion.geometry.so3 import exp as so3_exp
    from kls_fusion.sim.sensors import truncated_normal

    prior = ExtrinsicsConfig()
    rng = _rng(seed, 11, sum(map(ord, platform)))
    u = variation.lever_fraction
    auto = platform == "automotive"
    l_g_nom = np.array(AUTOMOTIVE_L_GNSS if auto else NOMINAL_L_GNSS, dtype=float)
    l_s_nom = np.array(NOMINAL_L_SCANNER, dtype=float)
    r_nom = np.zeros(3) if auto else np.array(NOMINAL_R_AXIS_IMU, dtype=float)
    l_g = l_g_nom + truncated_normal(rng, 3) * u * prior.l_gnss_sigma
    l_s = l_s_nom + truncated_normal(rng, 3) * u * prior.l_scanner_sigma
    err_deg = truncated_normal(rng, 3) * u * prior.boresight_sigma_deg
    r_true = r_nom if auto else r_nom + np.append(rng.uniform(-0.003, 0.003, 2), 0.0)
    bore = np.asarray(variation.boresight_nominal_deg, dtype=float)
    P = axes_matrix(bore)
    M = P @ so3_exp(np.radians(err_deg))
    true = TrueCalibration(l_gnss=l_g, l_scanner=l_s, boresight_rpy_deg=np.degrees(np.array(matrix_to_euler_zyx(M))),
                           M_scanner=M, r_axis_imu=r_true, axes=P, boresight_error_deg=err_deg)
    nominal = TrueCalibration(l_gnss=l_g_nom, l_scanner=l_s_nom, boresight_rpy_deg=bore.copy(), M_scanner=P,
                              r_axis_imu=r_nom, axes=P, boresight_error_deg=np.zeros(3))
    return true, nominal


def _draw_nominal_calibration(seed: int) -> tuple[TrueCalibration, TrueCalibration]:
    rng = _rng(seed, 1)

    def mm_offsets() -> np.ndarray:
        return rng.uniform(0.003, 0.008, 3) * rng.choice([-1.0, 1.0], 3)

    l_g_nom, l_s_nom, r_nom = (np.array(v, dtype=float) for v in (NOMINAL_L_GNSS, NOMINAL_L_SCANNER, NOMINAL_R_AXIS_IMU))
    rpy = rng.uniform(0.01, 0.05, 3) * rng.choice([-1.0, 1.0], 3)
    r_true = r_nom + np.append(rng.uniform(-0.003, 0.003, 2), 0.0)

    def cal(l_g: np.ndarray, l_s: np.ndarray, rpy_deg: np.ndarray, r: np.ndarray) -> TrueCalibration:
        M = euler_zyx_to_matrix(*np.radians(rpy_deg))
        return TrueCalibration(l_gnss=l_g, l_scanner=l_s, boresight_rpy_deg=rpy_deg, M_scanner=M, r_axis_imu=r)

    true = cal(l_g_nom + mm_offsets(), l_s_nom + mm_offsets(), rpy, r_true)
    nominal = cal(l_g_nom, l_s_nom, np.zeros(3), r_nom)
    return true, nominal


def _events(given: tuple[tuple[float, float], ...] | None, default: tuple[tuple[float, float], ...],
            duration: float) -> list[tuple[float, float]]:
    events = default if given is None else given
    out = []
    for start, length in events:
        if length <= 0 or start < 0:
            raise ConfigError(f"simulate: GNSS event (start {start}, length {length}) must have start >= 0, length > 0")
        if start < duration:
            out.append((float(start), float(min(length, duration - start))))
    return out


@dataclass(frozen=True, eq=False)
class SimRun:
    """Everything of a run that is not written yet: scene (None when only the layout was
    needed), truth trajectory, calibration, error realizations, sensor specs."""

    settings: SimSettings
    scene: Scene | None
    layout: SceneLayout
    truth: TruthTrajectory
    calibration: TrueCalibration
    nominal: TrueCalibration
    imu_errors: ImuErrors
    imu_spec: ImuErrorSpec
    gnss_spec: GnssSpec
    gnss_errors: GnssErrors
    gnss_t_ns: np.ndarray  # relative ns of all epochs < duration
    scanner: ScannerSpec
    duration_s: float
    outages: list[tuple[float, float]]
    floats: list[tuple[float, float]]
    variation: Variation | None = None
    datasheet_imu: ImuErrorSpec | None = None  # the config's IMU (imu_spec: the data's, noise x factor)

    @property
    def lidar(self) -> bool:
        """A scanner on the platform (points topic, scene, reference cloud)."""
        return platform_spec(self.settings.platform).lidar

    @property
    def encoder(self) -> bool:
        """An encoder topic in the bag."""
        return platform_spec(self.settings.platform).rotating_head and self.settings.include_encoder_topic


def scheduled_stops(spec: PlatformSpec, layout: SceneLayout, settings: SimSettings) -> PlatformSpec:
    """``spec`` with ``settings.stops`` stops of ``settings.stop_s`` s (default 20 s) spread evenly over the
    run's driving time (the duration less the static start and the holds; the whole route when the
    duration is None)."""
    n = int(settings.stops or 0)
    hold = 20.0 if settings.stop_s is None else float(settings.stop_s)
    if n == 0:
        return dataclasses.replace(spec, stops=0)
    if settings.duration is None:
        end = build_base_trajectory(dataclasses.replace(spec, stops=0), layout, settings.seed).t_end - spec.static_end_s
    else:
        end = float(settings.duration)
    drive = end - spec.static_start_s - n * hold
    if drive < 10.0 * (n + 1):
        raise ConfigError(f"simulate: {n} stops of {hold:g} s leave {drive:.0f} s of driving in the run; "
                          f"at least {10 * (n + 1)} s are needed (a longer --duration or fewer --stops)")
    at = tuple(spec.static_start_s + drive * (k + 1) / (n + 1) for k in range(n))
    return dataclasses.replace(spec, stops=n, stop_s=(hold, hold), stop_at_s=at)


def prepare_run(settings: SimSettings, scene: Scene | None = None, *, build_mesh: bool = True) -> SimRun:
    """Build the scene, trajectory, calibration and error realizations of a run (no I/O).

    ``scene``: an already built scene (reused if its seed matches); ``build_mesh=False``:
    only the scene layout (enough for trajectories and IMU/GNSS/encoder data).
    """
    spec = platform_spec(settings.platform)
    if settings.static_start_s is not None:
        spec = dataclasses.replace(spec, static_start_s=float(settings.static_start_s))
    scene_seed = settings.seed if settings.scene_seed is None else settings.scene_seed
    if scene is not None and scene.seed != scene_seed:
        scene = None
    if scene is None and build_mesh and spec.lidar:
        scene = cached_scene(scene_seed)
    layout = scene.layout if scene is not None else scene_layout(scene_seed)
    if settings.stops is not None:
        spec = scheduled_stops(spec, layout, settings)
    base: BaseTrajectory = build_base_trajectory(spec, layout, settings.seed)
    if settings.duration is not None:
        duration = float(settings.duration)
    elif spec.default_duration_s is not None:
        duration = min(float(spec.default_duration_s), base.t_end)
    else:
        duration = base.t_end
    if duration > base.t_end + 1e-9:
        raise ConfigError(f"simulate: duration {duration:.1f} s exceeds the {settings.platform} run "
                          f"({base.t_end:.1f} s)")
    rng = _rng(settings.seed, 7)
    head = HeadProfile(
        rate=np.radians(settings.rotation_rate_deg_s),
        period=settings.reversal_period_s,
        ramp=settings.reversal_ramp_s,
        theta0=float(rng.uniform(-np.pi, np.pi)),
        direction=1,
        first_reversal=settings.reversal_period_s,
        enabled=settings.head_rotation and spec.rotating_head,
    )
    auto = settings.platform == "automotive"
    variation = draw_variation(settings, base.t_end, automotive=auto)
    true, nominal = draw_calibration(settings.seed, variation, settings.platform)
    true = dataclasses.replace(true, encoder_offset_deg=variation.encoder_offset_deg)
    truth = TruthTrajectory(base=base, head=head, r_axis_imu=true.r_axis_imu,
                            origin_lla=np.asarray(settings.site_origin_lla, dtype=float),
                            R_head_imu=variation.R_head_imu)
    datasheet = dataclasses.replace(AUTOMOTIVE_IMU if auto else ImuErrorSpec(), delay_s=variation.imu_delay_s,
                                    noise_free=not settings.imu_noise)
    f = variation.noise_factor
    imu_spec = datasheet if f == 1.0 else dataclasses.replace(
        datasheet, gyro_noise_density=datasheet.gyro_noise_density * f,
        accel_noise_density=datasheet.accel_noise_density * f)
    imu_spec = dataclasses.replace(imu_spec, scale_sigma_ppm=variation.scale_sigma_ppm)
    imu_errors = draw_imu_errors(imu_spec, base.t_end, _rng(settings.seed, 2))
    gm = variation.gnss
    gnss_spec = GnssSpec(rate_hz=settings.gnss_rate_hz, float_status=settings.float_status)
    if auto:
        gnss_spec = dataclasses.replace(gnss_spec, sigma_h=gm.sigma_h, sigma_v=gm.sigma_v)
    outages = _events(settings.outages, DEFAULT_OUTAGES[settings.platform], duration)
    default_floats = DEFAULT_FLOATS[settings.platform] if gm.kind == "rtk" else gm.floats
    floats = _events(settings.float_periods, default_floats, duration)
    n_full = int(math.floor(base.t_end * settings.gnss_rate_hz)) + 1
    t_ns_full = np.round(np.arange(n_full) * (1e9 / settings.gnss_rate_hz)).astype(np.int64)
    if gm.kind == "rtk":
        gnss_errors = draw_gnss_errors(gnss_spec, t_ns_full * 1e-9, floats, outages, _rng(settings.seed, 3))
    else:
        if settings.variant != "nominal":
            gnss_spec = dataclasses.replace(gnss_spec, float_status=gm.float_status)
        gnss_errors = draw_gnss_model_errors(gm, settings.gnss_rate_hz, t_ns_full * 1e-9, floats, outages,
                                             _rng(settings.seed, 3))
    if not settings.gnss_noise:
        gnss_errors = dataclasses.replace(gnss_errors, error=np.zeros_like(gnss_errors.error))
    scanner = ScannerSpec(pulse_rate_hz=settings.points_per_second, line_rate_hz=settings.line_rate_hz,
                          range_noise=settings.range_noise, max_range=settings.max_range,
                          message_rate_hz=settings.scan_rate_hz)
    return SimRun(settings=settings, scene=scene, layout=layout, truth=truth, calibration=true, nominal=nominal,
                  imu_errors=imu_errors, imu_spec=imu_spec, gnss_spec=gnss_spec, gnss_errors=gnss_errors,
                  gnss_t_ns=t_ns_full[t_ns_full < round(duration * 1e9)], scanner=scanner, duration_s=duration,
                  outages=outages, floats=floats, variation=variation, datasheet_imu=datasheet)


# ----------------------------------------------------------------------------------- per chunk


def _grid(rate_hz: float, lo_ns: int, hi_ns: int, shift_ns: int = 0) -> np.ndarray:
    """Indices k >= 0 of a rate grid whose times round(k 1e9/rate) + shift lie in [lo, hi)."""
    dt = 1e9 / rate_hz
    k0 = max(0, int(math.floor((lo_ns - shift_ns) / dt)) - 1)
    k1 = max(0, int(math.ceil((hi_ns - shift_ns) / dt)) + 1)
    k = np.arange(k0, k1, dtype=np.int64)
    t = np.round(k * dt).astype(np.int64) + shift_ns
    return k[(t >= lo_ns) & (t < hi_ns)]


def _scan_chunk(run: SimRun, caster: RayCaster, w_first: int, w_last: int, end_ns: int) -> dict[str, np.ndarray]:
    """Returns of the pulses of scan windows w_first..w_last (relative ns, before ``end_ns``).

    Whole windows are simulated with random streams seeded per window (so that the data do
    not depend on the chunking or the run's end); pulses at or after ``end_ns`` are dropped.
    """
    sc = run.scanner
    dt_ns = int(round(1e9 / sc.message_rate_hz))
    t_rel, el = pulse_window(sc, w_first * dt_ns, (w_last + 1) * dt_ns)
    d_s = scanner_directions(el)
    cal = run.calibration
    if cal.axes is not None:  # the same beams, the data in the scanner's own (permuted) axes
        d_s = d_s @ cal.axes
    o_map, d_map = run.truth.imu_to_map(t_rel * 1e-9, cal.l_scanner, d_s @ cal.M_scanner.T)
    hits = caster.cast(o_map, d_map, sc.max_range)
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, d_map))
    ok = hits.hit & (hits.range >= sc.min_range) & (cos_inc > 0.01)
    idx = np.flatnonzero(ok)
    r_true = hits.range[idx]
    tri = hits.triangle[idx]
    albedo = CLASS_ALBEDO[run.scene.class_id[tri]]
    r_meas = np.empty(idx.size)
    inten = np.empty(idx.size, dtype=np.float32)
    bounds = np.searchsorted(t_rel[idx], np.arange(w_first, w_last + 2) * dt_ns)
    for w, a, b in zip(range(w_first, w_last + 1), bounds[:-1], bounds[1:]):
        rng = _rng(run.settings.seed, 5, w)
        r_meas[a:b] = r_true[a:b] + rng.normal(size=b - a) * sc.range_noise
        inten[a:b] = intensities(albedo[a:b], cos_inc[idx[a:b]], rng)
    keep = t_rel[idx] < end_ns
    return {
        "t_rel_ns": t_rel[idx][keep],
        "xyz": (d_s[idx] * r_meas[:, None])[keep],
        "intensity": inten[keep],
        "triangle": tri[keep],
        "range_true": r_true[keep],
        "n_pulses": np.array(int(np.count_nonzero(t_rel < end_ns))),
    }


def _imu_chunk(run: SimRun, lo_ns: int, hi_ns: int, chunk: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IMU samples whose stamps lie in [lo, hi): (stamp rel ns, gyro, accel)."""
    st = run.settings
    delay_ns = int(round(run.imu_errors.delay_s * 1e9))
    end_ns = int(round(run.duration_s * 1e9))
    k = _grid(st.imu_rate_hz, lo_ns, hi_ns, delay_ns)
    t_phys_ns = np.round(k * (1e9 / st.imu_rate_hz)).astype(np.int64)
    t = t_phys_ns * 1e-9
    f, w = run.truth.imu_truth(t) if t.size else (np.zeros((0, 3)), np.zeros((0, 3)))
    # noise for the whole chunk (independent of the run's end), then samples after the end dropped
    gyro, accel = run.imu_errors.apply(t, f, w, st.imu_rate_hz, _rng(st.seed, 4, chunk))
    keep = t_phys_ns < end_ns
    return t_phys_ns[keep] + delay_ns, gyro[keep], accel[keep]


def imu_samples(run: SimRun, t0: float, t1: float) -> Any:
    """The IMU messages' content with stamps in [t0, t1) s (relative): ImuSamples with
    absolute stamps, bit-identical to what :func:`simulate` writes into the bag."""
    from kls_fusion.types import ImuSamples

    chunk_ns = int(round(run.settings.chunk_s * 1e9))
    lo_ns, hi_ns = int(round(t0 * 1e9)), int(round(t1 * 1e9))
    parts = []
    for c in range(max(0, lo_ns // chunk_ns), hi_ns // chunk_ns + 1):
        stamp, gyro, accel = _imu_chunk(run, c * chunk_ns, (c + 1) * chunk_ns, c)
        keep = (stamp >= lo_ns) & (stamp < hi_ns)
        parts.append(ImuSamples(t_ns=stamp[keep] + int(run.settings.start_time_ns), gyro=gyro[keep], accel=accel[keep]))
    return ImuSamples.concat(parts)


def simulate(settings: SimSettings, out_dir: str | Path, *, scene: Scene | None = None,
             progress: Any = None) -> SimResult:
    """Simulate a run and write bag, config and truth into ``out_dir`` (see module doc).

    ``scene``: reuse an already built scene of the same seed (tests).  ``progress``:
    optional callable(fraction) called after each chunk.  Raises DataError if
    ``out_dir/bag`` exists.
    """
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.io.bags import BagWriter
    from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, Scan
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.joint_state import frame_angles_to_msgs
    from msg_adapters.navsatfix import gnss_to_msgs
    from msg_adapters.pointcloud2 import scan_to_msg

    wall0 = time.perf_counter()
    out_dir = Path(out_dir)
    bag_path = out_dir / "bag"
    if bag_path.exists():
        raise DataError(f"simulate: {bag_path} exists already; choose a new --out folder")
    truth_dir = out_dir / "truth"
    truth_dir.mkdir(parents=True, exist_ok=True)
    run = prepare_run(settings, scene)
    st = settings
    caster = RayCaster.for_scene(run.scene) if run.lidar else None
    frame = LocalFrame(st.site_origin_lla)
    start = int(st.start_time_ns)
    end_ns = int(round(run.duration_s * 1e9))
    chunk_ns = int(round(st.chunk_s * 1e9))
    scan_dt_ns = int(round(1e9 / st.scan_rate_hz))
    gnss_latency_ns = int(round(run.gnss_spec.latency_s * 1e9))
    delay_ns = int(round(run.imu_errors.delay_s * 1e9))
    n_chunks = int(math.ceil((end_ns + max(scan_dt_ns, gnss_latency_ns, delay_ns) + 1) / chunk_ns))
    topics = {name: tm for name, tm in TOPICS.items()
              if (name != "frame_angle" or run.encoder) and (name != "points" or run.lidar)}
    counts = {name: 0 for name in topics}
    n_pulses = n_points = 0
    point_truth: list[dict[str, np.ndarray]] = []
    ge = run.gnss_errors
    sheet = run.datasheet_imu or run.imu_spec  # the driver reports the datasheet's noise
    gyro_var = sheet.gyro_noise_density**2 * st.imu_rate_hz
    accel_var = sheet.accel_noise_density**2 * st.imu_rate_hz

    with BagWriter(bag_path, storage=st.storage) as writer:
        for topic, msgtype in topics.values():
            writer.add_topic(topic, msgtype)
        for c in range(n_chunks):
            lo, hi = c * chunk_ns, (c + 1) * chunk_ns
            out: list[tuple[int, int, str, Any]] = []  # (log ns, order, topic, msg)
            # IMU
            stamp, gyro, accel = _imu_chunk(run, lo, hi, c)
            if stamp.size:
                msgs = imu_to_msgs(ImuSamples(t_ns=stamp + start, gyro=gyro, accel=accel), frame_id="imu",
                                   gyro_variance=0.0 if not st.imu_noise else gyro_var,
                                   accel_variance=0.0 if not st.imu_noise else accel_var)
                out += [(int(s), 0, TOPICS["imu"][0], m) for s, m in zip(stamp, msgs)]
            # encoder
            if run.encoder:
                k = _grid(st.encoder_rate_hz, lo, min(hi, end_ns))
                t_ns = np.round(k * (1e9 / st.encoder_rate_hz)).astype(np.int64)
                if t_ns.size:
                    theta, rate, _ = run.truth.head.angle(t_ns * 1e-9)
                    reading = theta - math.radians(run.variation.encoder_offset_deg) if run.variation else theta
                    msgs = frame_angles_to_msgs(FrameAngles(t_ns=t_ns + start, angle=wrap_angle(reading)),
                                                joint_name="frame", velocity=rate)
                    out += [(int(s), 1, TOPICS["frame_angle"][0], m) for s, m in zip(t_ns, msgs)]
            # GNSS (log time = stamp + latency)
            sel = np.flatnonzero((run.gnss_t_ns + gnss_latency_ns >= lo) & (run.gnss_t_ns + gnss_latency_ns < hi)
                                 & ge.published[: run.gnss_t_ns.size])
            if sel.size:
                t_ns = run.gnss_t_ns[sel]
                p, R = run.truth.pose(t_ns * 1e-9)
                antenna = p + R @ run.calibration.l_gnss
                lla = frame.enu_to_lla(antenna + ge.error[sel])
                sig = ge.sigma[sel]
                cov = np.zeros((sel.size, 3, 3))
                cov[:, [0, 1, 2], [0, 1, 2]] = sig**2
                status = np.where(ge.floating[sel], run.gnss_spec.float_status, 2).astype(np.int8)
                fixes = GnssFixes(t_ns=t_ns + start, lla=lla, cov=cov, status=status,
                                  cov_type=np.full(sel.size, run.gnss_spec.cov_type, dtype=np.int8))
                msgs = gnss_to_msgs(fixes, frame_id="gnss")
                out += [(int(s) + gnss_latency_ns, 2, TOPICS["gnss"][0], m) for s, m in zip(t_ns, msgs)]
            # point clouds: windows whose log time (window end) lies in [lo, hi)
            windows = [w for w in range(max(0, lo // scan_dt_ns - 1), hi // scan_dt_ns + 1)
                       if lo <= (w + 1) * scan_dt_ns < hi and w * scan_dt_ns < end_ns] if run.lidar else []
            if windows:
                _w0, w1 = windows[0] * scan_dt_ns, (windows[-1] + 1) * scan_dt_ns
                pts = _scan_chunk(run, caster, windows[0], windows[-1], end_ns)
                n_pulses += int(pts["n_pulses"])
                n_points += int(pts["t_rel_ns"].size)
                if st.save_point_truth:
                    point_truth.append({k: v for k, v in pts.items() if k != "n_pulses"})
                bounds = np.searchsorted(pts["t_rel_ns"], [w * scan_dt_ns for w in windows] + [w1])
                for i, w in enumerate(windows):
                    a, b = bounds[i], bounds[i + 1]
                    scan = Scan(t_ns=pts["t_rel_ns"][a:b] + start, xyz=pts["xyz"][a:b],
                                intensity=pts["intensity"][a:b], stamp_ns=start + w * scan_dt_ns,
                                time_source=st.time_convention)
                    msg = scan_to_msg(scan, time_convention=st.time_convention, frame_id="scanner")
                    out.append(((w + 1) * scan_dt_ns, 3, TOPICS["points"][0], msg))
            out.sort(key=lambda item: (item[0], item[1]))
            for log_ns, _, topic, msg in out:
                writer.write(topic, start + log_ns, msg)
            for name, (topic, _) in topics.items():
                counts[name] += sum(1 for item in out if item[2] == topic)
            if progress is not None:
                progress((c + 1) / n_chunks)

    # ---- config and truth
    config_path = out_dir / "config.yaml"
    write_config(run, config_path)
    write_truth(run, truth_dir, point_truth)
    n_ref = 0
    if st.reference_cloud and caster is not None:
        n_ref = write_reference_cloud(run, caster, truth_dir / "reference.laz")
    if st.write_scene and run.scene is not None:
        write_scene(run.scene, truth_dir / "scene.ply", truth_dir / "scene_labels.npz", st.site_origin_lla)
    return SimResult(
        out_dir=out_dir, bag_path=bag_path, config_path=config_path, truth_dir=truth_dir, settings=st,
        duration_s=run.duration_s, truth=run.truth, calibration=run.calibration, nominal=run.nominal,
        imu_errors=run.imu_errors, gnss_errors=run.gnss_errors, scene=run.scene, message_counts=counts,
        n_pulses=n_pulses, n_points=n_points, n_reference_points=n_ref,
        wall_time_s=time.perf_counter() - wall0, variation=run.variation,
    )


# ----------------------------------------------------------------------------------- outputs


def nominal_config_dict(run: SimRun) -> dict[str, Any]:
    """The ``ros__parameters`` of the config.yaml written next to the bag: the nominal calibration
    (CAD lever arms, the design's boresight) and the datasheet's noise in every variant.

    Without a scanner (automotive): ``topics.points`` and ``topics.frame_angle`` are "" and
    the GNSS classification accepts the receiver's normal 5-10 cm as fixed.
    """
    from kls_fusion.sim.variants import DELAY_PRIOR_SIGMA_S, SCALE_PRIOR_SIGMA_PPM

    st, nom = run.settings, run.nominal
    spec = run.datasheet_imu or run.imu_spec
    out = {
        "frame": {"origin_lla": [float(v) for v in st.site_origin_lla]},
        "extrinsics": {
            "l_gnss": nom.l_gnss.tolist(),
            "l_scanner": nom.l_scanner.tolist(),
            "boresight_rpy_deg": nom.boresight_rpy_deg.tolist(),
            "encoder_offset_deg": 0.0,
            "l_base_imu": nom.r_axis_imu.tolist(),
            # estimated on every platform: with the swept sensitivity of the trajectory's departure the
            # walker's trajectory is better with it (full walk: 19.8 mm, roll/pitch 0.0026 deg, precision
            # 3.7 mm, against 21.1 mm and 0.0097 deg with the mount held at its nominal values; README)
            "estimate_l_scanner": True,
            "estimate_boresight": True,
        },
        "imu": {
            "rate_hz": float(st.imu_rate_hz),
            "gyro.noise_density": float(spec.gyro_noise_density),
            "accel.noise_density": float(spec.accel_noise_density),
            "gyro.bias_random_walk": float(spec.gyro_bias_random_walk),
            "accel.bias_random_walk": float(spec.accel_bias_random_walk),
            "gyro.bias_instability": float(spec.gyro_bias_instability),
            "accel.bias_instability": float(spec.accel_bias_instability),
            "gyro.turn_on_bias_sigma": float(spec.gyro_turn_on_sigma),
            "accel.turn_on_bias_sigma": float(spec.accel_turn_on_sigma),
            "gyro.scale_sigma_ppm": SCALE_PRIOR_SIGMA_PPM,
            "accel.scale_sigma_ppm": SCALE_PRIOR_SIGMA_PPM,
            "delay_s": 0.0,
            "delay_sigma_s": DELAY_PRIOR_SIGMA_S,
        },
        "lidar": {"point_time.convention": st.time_convention},
        # wheeled platforms: the live smoother's motion constraint at the no-slip point p_ref
        # (p_base = p_ref + R_map_base l_ref_axis, so p_ref sits at -l_ref_axis in base axes)
        "live": {
            "nhc.enabled": st.platform != "foot",
            "nhc.point_base": (-np.asarray(run.truth.base.l_ref_axis, dtype=float)).tolist(),
        },
    }
    if not run.lidar:
        out["topics"] = {"points": "", "frame_angle": "" if not run.encoder else TOPICS["frame_angle"][0]}
        out["extrinsics"].update(estimate_l_scanner=False, estimate_boresight=False)
        out["gnss"] = {"fixed": {"max_sigma_h": AUTOMOTIVE_FIXED_MAX_SIGMA_H}}
    return out


def write_config(run: SimRun, path: Path) -> None:
    """config.yaml: the kls_fusion parameter file for ``kls-fusion process`` (nominal values)."""
    from kls_fusion.config import config_from_dict, dump_config

    dump_config(config_from_dict(nominal_config_dict(run)), path)


def _pose_samples(t_ns_rel: np.ndarray, start: int, p: np.ndarray, R: np.ndarray) -> Any:
    from kls_fusion.types import PoseSamples

    return PoseSamples(t_ns=t_ns_rel + start, p=p, q=matrix_to_quat(R))


def write_truth(run: SimRun, truth_dir: Path, point_truth: list[dict[str, np.ndarray]] | None = None) -> None:
    """trajectory.tum, base_trajectory.tum, calibration.yaml, biases.npz, frame_angle.npz,
    gnss.npz, settings.yaml and (optional) points.npz into ``truth_dir``."""
    import yaml

    from kls_fusion.io.tum import write_tum

    st = run.settings
    start = int(st.start_time_ns)
    end_ns = int(round(run.duration_s * 1e9))
    k = np.arange(0, int(math.floor(run.duration_s * st.tum_rate_hz + 1e-9)) + 1)
    t_ns = np.round(k * (1e9 / st.tum_rate_hz)).astype(np.int64)
    t_ns = t_ns[t_ns <= end_ns]
    p, R = run.truth.pose(t_ns * 1e-9)
    write_tum(truth_dir / "trajectory.tum", _pose_samples(t_ns, start, p, R))
    pb, Rb = run.truth.base_pose(t_ns * 1e-9)
    write_tum(truth_dir / "base_trajectory.tum", _pose_samples(t_ns, start, pb, Rb))

    ie = run.imu_errors
    keep = (ie.bias_t >= -1.0) & (ie.bias_t <= run.duration_s + 1.0)
    np.savez_compressed(
        truth_dir / "biases.npz",
        t_ns=np.round(ie.bias_t[keep] * 1e9).astype(np.int64) + start,
        gyro_bias=ie.gyro_bias[keep],
        accel_bias=ie.accel_bias[keep],
        gyro_scale=ie.scale_gyro,
        accel_scale=ie.scale_accel,
        delay_s=ie.delay_s,
    )
    ke = np.arange(0, int(math.floor(run.duration_s * st.encoder_rate_hz - 1e-9)) + 1)
    te_ns = np.round(ke * (1e9 / st.encoder_rate_hz)).astype(np.int64)
    te_ns = te_ns[te_ns < end_ns]
    theta, rate, acc = run.truth.head.angle(te_ns * 1e-9)
    if run.encoder:
        np.savez_compressed(truth_dir / "frame_angle.npz", t_ns=te_ns + start, angle=theta, rate=rate,
                            acceleration=acc)
    n = run.gnss_t_ns.size
    tg = run.gnss_t_ns * 1e-9
    pg, Rg = run.truth.pose(tg)
    ge = run.gnss_errors
    extra = {}
    if ge.multipath is not None:
        extra["multipath"] = ge.multipath[:n]
    if ge.correlated is not None:
        extra["correlated_enu"] = ge.correlated[:n]
    model = run.variation.gnss.kind if run.variation is not None else "rtk"
    np.savez_compressed(truth_dir / "gnss.npz", t_ns=run.gnss_t_ns + start, antenna_enu=pg + Rg @ run.calibration.l_gnss,
                        error_enu=ge.error[:n], sigma=ge.sigma[:n], floating=ge.floating[:n],
                        published=ge.published[:n], model=np.array(model), **extra)
    if point_truth:
        cat = {key: np.concatenate([d[key] for d in point_truth]) for key in point_truth[0]}
        np.savez_compressed(truth_dir / "points.npz", t_ns=cat["t_rel_ns"] + start, triangle=cat["triangle"],
                            range_true=cat["range_true"], xyz_scanner=cat["xyz"])
    with open(truth_dir / "calibration.yaml", "w") as fh:
        yaml.safe_dump(truth_calibration_dict(run), fh, sort_keys=False)
    settings = dataclasses.asdict(st)
    settings["outages"] = [list(e) for e in run.outages]
    settings["float_periods"] = [list(e) for e in run.floats]
    settings["site_origin_lla"] = list(st.site_origin_lla)
    if st.boresight_nominal_deg is not None:
        settings["boresight_nominal_deg"] = [float(v) for v in st.boresight_nominal_deg]
    settings["duration"] = run.duration_s
    with open(truth_dir / "settings.yaml", "w") as fh:
        yaml.safe_dump(settings, fh, sort_keys=False)


def truth_calibration_dict(run: SimRun) -> dict[str, Any]:
    """The content of truth/calibration.yaml."""
    cal, ie, st, head = run.calibration, run.imu_errors, run.settings, run.truth.head
    var = run.variation
    sheet = run.datasheet_imu or ie.spec
    gm = var.gnss.to_dict() if var is not None and var.gnss.kind != "rtk" else {"model": "rtk"}
    t = np.arange(0.0, run.duration_s, 0.1)
    bg, ba = ie.bias_at(t)

    def lst(a: np.ndarray) -> list[Any]:
        return np.asarray(a, dtype=float).tolist()

    return {
        "platform": st.platform,
        "seed": st.seed,
        "duration_s": run.duration_s,
        "start_time_ns": int(st.start_time_ns),
        "site_origin_lla": [float(v) for v in st.site_origin_lla],
        "conventions": {
            "imu_pose": "R_map_imu = R_map_base Rz(theta); p_imu = p_base + R_map_imu l_base_imu",
            "scanner": "x_imu = M_s x_scanner + l_scanner (l_scanner in imu axes); M_s = Rz(y) Ry(p) Rx(r) "
                       "= scanner_axes Exp(boresight_error) (error in scanner axes)",
            "tilt": "R_map_imu = R_map_base Rz(theta) R_head_imu; the imu origin at R_map_base Rz(theta) "
                    "R_head_imu l_base_imu from the base origin",
            "gnss": "antenna = p_imu + R_map_imu l_gnss (l_gnss in imu axes)",
            "imu_model": "f~(s) = (1 + scale) f(s - delay) + bias(s - delay) + noise, same for omega",
            "times": "trajectory.tum in physical time; IMU header stamp = physical time + delay",
        },
        "extrinsics": {
            "l_gnss": lst(cal.l_gnss),
            "l_scanner": lst(cal.l_scanner),
            "boresight_rpy_deg": lst(cal.boresight_rpy_deg),
            "M_scanner": [lst(r) for r in cal.M_scanner],
            "l_base_imu": lst(cal.r_axis_imu),
            "l_ref_axis_base": lst(run.truth.base.l_ref_axis),
            "encoder_offset_deg": float(cal.encoder_offset_deg),
            "boresight_error_deg": lst(cal.boresight_error_deg if cal.boresight_error_deg is not None
                                       else np.degrees(so3_log(cal.M_scanner))),
            "scanner_axes": [lst(r) for r in (cal.axes if cal.axes is not None else np.eye(3))],
            "imu_axis_tilt_deg": float(var.axis_tilt_deg) if var is not None else 0.0,
            "R_head_imu": [lst(r) for r in (run.truth.R_head_imu if run.truth.R_head_imu is not None else np.eye(3))],
        },
        "nominal_extrinsics": {
            "l_gnss": lst(run.nominal.l_gnss),
            "l_scanner": lst(run.nominal.l_scanner),
            "boresight_rpy_deg": lst(run.nominal.boresight_rpy_deg),
            "l_base_imu": lst(run.nominal.r_axis_imu),
        },
        "imu": {
            "delay_s": float(ie.delay_s),
            "gyro_scale_ppm": lst(ie.scale_gyro * 1e6),
            "accel_scale_ppm": lst(ie.scale_accel * 1e6),
            "gyro_turn_on_bias": lst(ie.turn_on_gyro),
            "accel_turn_on_bias": lst(ie.turn_on_accel),
            "gyro_bias_mean": lst(bg.mean(axis=0)) if t.size else [0.0] * 3,
            "accel_bias_mean": lst(ba.mean(axis=0)) if t.size else [0.0] * 3,
            "biases_file": "biases.npz (t_ns, gyro_bias, accel_bias: piecewise linear, physical time)",
            "rate_hz": float(st.imu_rate_hz),
            "noise_free": bool(ie.spec.noise_free),
            "noise_factor": float(var.noise_factor) if var is not None else 1.0,
            "datasheet_gyro_noise_density": float(sheet.gyro_noise_density),
            "datasheet_accel_noise_density": float(sheet.accel_noise_density),
            "allan": {
                "gyro_noise_density": float(ie.spec.gyro_noise_density),
                "accel_noise_density": float(ie.spec.accel_noise_density),
                "gyro_bias_random_walk": float(ie.spec.gyro_bias_random_walk),
                "accel_bias_random_walk": float(ie.spec.accel_bias_random_walk),
                "gyro_bias_instability": float(ie.spec.gyro_bias_instability),
                "accel_bias_instability": float(ie.spec.accel_bias_instability),
                "bias_instability_model": f"Gauss-Markov, tau {ie.spec.bias_instability_tau_s} s",
            },
        },
        "head": {
            "rotation": bool(head.enabled),
            "rate_deg_s": float(np.degrees(head.rate)),
            "reversal_period_s": float(head.period),
            "reversal_ramp_s": float(head.ramp),
            "first_reversal_s": float(head.first_reversal),
            "theta0_deg": float(np.degrees(head.theta0)),
            "frame_angle_file": "frame_angle.npz (t_ns, angle unwrapped, rate, acceleration)",
        },
        "variant": var.to_dict() if var is not None else {"variant": "nominal"},
        "gnss": {
            "rate_hz": float(run.gnss_spec.rate_hz),
            "sigma_h": run.gnss_spec.sigma_h,
            "sigma_v": run.gnss_spec.sigma_v,
            "correlated_fraction": run.gnss_spec.correlated_fraction,
            "tau_s": run.gnss_spec.tau_s,
            "float_sigma_h": run.gnss_spec.float_sigma_h,
            "float_sigma_v": run.gnss_spec.float_sigma_v,
            "float_status": int(run.gnss_spec.float_status),
            "latency_s": run.gnss_spec.latency_s,
            "outages": [list(e) for e in run.outages],
            "float_periods": [list(e) for e in run.floats],
            "file": "gnss.npz (t_ns, antenna_enu true, error_enu, sigma, floating, published, model; "
                    "models other than rtk: multipath (in a burst), correlated_enu (the Gauss-Markov part))",
            **gm,
        },
        "scanner": {
            "pulse_rate_hz": float(run.scanner.pulse_rate_hz),
            "line_rate_hz": float(run.scanner.pulse_rate_hz / run.scanner.pulses_per_line),
            "pulses_per_line": int(run.scanner.pulses_per_line),
            "elevation_deg": [run.scanner.el_min_deg, run.scanner.el_max_deg],
            "range_noise": float(run.scanner.range_noise),
            "min_range": float(run.scanner.min_range),
            "max_range": float(run.scanner.max_range),
        },
        "trajectory": {
            "route_length_m": float(run.truth.base.route_length),
            "full_run_s": float(run.truth.base.t_end),
            "stops_s": list(run.truth.base.stop_times),
            "potholes": [list(p) for p in run.truth.base.potholes],  # front-wheel time s, peak accel, duration s, side
        },
    }


def reference_stations(run: SimRun) -> np.ndarray:
    """(k, 3) TLS station positions: every ``reference_spacing_m`` along the travelled path,
    skipping places already covered (repeated passes), 1.6 m above the surface."""
    st = run.settings
    base = run.truth.base
    t = np.arange(0.0, run.duration_s, 0.1)
    if t.size == 0:
        return np.zeros((0, 3))
    (y,) = base.evaluate(t, order=0)
    xy = y[:, :2]
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    marks = np.arange(0.0, d[-1] + 1e-9, st.reference_spacing_m)
    idx = np.searchsorted(d, marks).clip(0, len(d) - 1)
    stations: list[np.ndarray] = []
    for p in xy[idx]:
        if all(np.linalg.norm(p - q) > 0.5 * st.reference_spacing_m for q in stations):
            stations.append(p)
    s = np.array(stations)
    z = run.layout.surface_z(s[:, 0], s[:, 1]) + 1.6
    return np.column_stack([s, z])


def write_reference_cloud(run: SimRun, caster: RayCaster, path: Path) -> int:
    """Static panoramic scans (azimuth 360 deg, elevation -45..90 deg) from the stations,
    ``reference_noise`` m range noise, within ``reference_max_range``; streamed to LAZ."""
    from kls_fusion.io.clouds import CloudCRS, CloudWriter

    st = run.settings
    stations = reference_stations(run)
    rng = _rng(st.seed, 6)
    step = np.radians(st.reference_step_deg)
    az = np.arange(0.0, 2 * np.pi, step)
    el = np.arange(np.radians(-45.0), np.radians(90.0) + 1e-12, step)
    A, E = np.meshgrid(az, el, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    count = 0
    with CloudWriter(path, crs=CloudCRS(origin_lla=tuple(float(v) for v in st.site_origin_lla)),
                     offset=np.round(0.5 * (run.scene.vertices.min(axis=0) + run.scene.vertices.max(axis=0)))) as w:
        for o in stations:
            hits = caster.cast(np.broadcast_to(o, dirs.shape), dirs, st.reference_max_range)
            ok = hits.hit & (hits.range > 0.5)
            r = hits.range[ok] + rng.normal(size=int(ok.sum())) * st.reference_noise
            xyz = o + dirs[ok] * r[:, None]
            cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[ok], dirs[ok]))
            inten = intensities(CLASS_ALBEDO[run.scene.class_id[hits.triangle[ok]]], cos_inc, rng)
            w.write(xyz, intensity=inten)
            count += int(ok.sum())
    return count
