"""The one configuration: a ROS 2 parameter YAML ``kls_fusion: ros__parameters: {...}``.

Sections are frozen dataclasses with defaults, grouped into subsections (``lidar.features``,
``solver.kalman``, ...); ROS 2 flattens them to dotted parameter names (``lidar.features.voxel``),
and a file may use either form.  :func:`load_config` validates names, types, shapes and ranges
and names the offending key with its full dotted path (``imu.gyro.noise_density``) on error;
:func:`dump_config` writes the effective configuration back in the same layout, so
every output folder carries the config that produced it.  Units are in the field names'
docs: SI units throughout (m, s, rad/s, m/s^2) except where a name says ``_deg`` or ``_ppm``.
"""
from __future__ import annotations

import dataclasses
import math
import typing
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kls_fusion.errors import ConfigError

ROOT_KEY = "kls_fusion"
PARAMS_KEY = "ros__parameters"



@dataclass(frozen=True)
class TopicsConfig:
    """Input topic names."""

    imu: str = "/imu/data"
    gnss: str = "/gnss/fix"
    frame_angle: str = "/scanner/frame_angle"
    points: str = "/scanner/points"
    frame_joint_name: str = "frame"  # JointState name of the rotating head


@dataclass(frozen=True)
class FrameConfig:
    """Map frame: local ENU at origin_lla (deg, deg, m); empty list = first RTK-fixed fix."""

    origin_lla: list[float] = field(default_factory=list)
    # CRS of the output cloud: 0 = map ENU at the origin; an EPSG code (25832) or a CRS string PROJ reads
    # ("EPSG:25832+7837" with gravity-related heights, WKT, PROJ JSON); see kls_fusion.io.crs
    output_crs: int | str = 0
    # frame of trajectory.tum / .csv / .sbet / _smrmsg.out: "imu" (the rotating head) or "base_link" (the
    # non-rotating platform through the head model, kls_fusion.pipeline.platform_frame)
    trajectory_frame: str = "imu"


@dataclass(frozen=True)
class ExtrinsicsConfig:
    """Mounting: x_imu = M_s x_scanner + l_s (l_s in imu axes); antenna at l_g in imu axes.

    The scanner's mounting has two parts: ``scanner_axes``, the nominal axes from the drawing (entry i
    names the imu axis, with sign, along which the scanner's i-th axis points: ``"y,-x,z"`` is a
    scanner turned 90 deg about z), and the small estimated ``boresight_rpy_deg``:
    M_s = A(scanner_axes) Rz(yaw) Ry(pitch) Rx(roll).  The head model
    (:class:`kls_fusion.geometry.head.HeadModel`): R_base_imu = Rz(encoder_sense * angle +
    encoder_offset_deg) Exp([axis_tilt_deg, 0]), the imu tilted by ``axis_tilt_deg`` (x, y) against
    the rotation axis.  ``*_sigma`` are the prior 1-sigma of the nominal values when estimated.
    """

    l_gnss: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.3])  # m, imu axes
    l_gnss_sigma: float = 0.05  # m
    estimate_l_gnss: bool = True
    l_scanner: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.1])  # m, imu axes
    l_scanner_sigma: float = 0.005  # m, prior of the mount's lever arm (a surveyed or manufacturer's value)
    estimate_l_scanner: bool = True
    scanner_axes: str = "x,y,z"  # nominal scanner axes in imu axes, signed permutation (see the class doc)
    boresight_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # deg, after scanner_axes
    boresight_sigma_deg: float = 0.5
    estimate_boresight: bool = True
    encoder_offset_deg: float = 0.0  # deg, head angle at an encoder reading of 0
    encoder_sense: int = 1  # +1: the encoder counts about +z of the head frame, -1: the other way
    axis_tilt_deg: list[float] = field(default_factory=lambda: [0.0, 0.0])  # deg, imu tilt against the rotation axis (x, y)
    axis_tilt_sigma_deg: float = 0.5  # deg, prior 1-sigma of axis_tilt_deg for its fit to the final trajectory
    estimate_axis_tilt: bool = True  # base_link outputs use the tilt fitted to the final trajectory where observable
    l_base_imu: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # m, imu origin from the base origin on the head's axis, imu axes


@dataclass(frozen=True)
class GyroConfig:
    """Gyroscope error model (Allan-variance parameters, IEEE 952) and calibration priors.

    noise_density: angle random walk N, rad/s/sqrt(Hz); bias_random_walk: rate random walk
    K, rad/s^2/sqrt(Hz); bias_instability: B, rad/s; turn_on_bias_sigma: prior 1-sigma of the
    initial bias, rad/s; scale_sigma_ppm: prior 1-sigma of the scale factors.  The priors per
    axis x, y, z come from ``kls-fusion calibrate`` (rotating head); empty sigma lists mean
    scale_sigma_ppm / turn_on_bias_sigma for every axis.
    """

    noise_density: float = 1.0e-4
    bias_random_walk: float = 2.0e-6
    bias_instability: float = 2.0e-5
    turn_on_bias_sigma: float = 5.0e-3
    scale_sigma_ppm: float = 1000.0
    scale_prior_ppm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # prior mean of the scale factors, ppm
    scale_prior_sigma_ppm: list[float] = field(default_factory=list)  # their 1-sigma, ppm
    bias_prior: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # prior mean turn-on bias, rad/s
    bias_prior_sigma: list[float] = field(default_factory=list)  # its 1-sigma, rad/s
    saturation: float = 8.7  # rad/s; samples at or above are dropped


@dataclass(frozen=True)
class AccelConfig:
    """Accelerometer error model (Allan-variance parameters, IEEE 952) and priors.

    noise_density: velocity random walk, m/s^2/sqrt(Hz); bias_random_walk: m/s^3/sqrt(Hz);
    bias_instability: m/s^2; turn_on_bias_sigma: prior 1-sigma of the initial bias, m/s^2;
    scale_sigma_ppm: prior 1-sigma of the scale factors.
    """

    noise_density: float = 1.0e-3
    bias_random_walk: float = 2.0e-5
    bias_instability: float = 2.0e-4
    turn_on_bias_sigma: float = 5.0e-2
    scale_sigma_ppm: float = 1000.0
    saturation: float = 78.0  # m/s^2; samples at or above are dropped


@dataclass(frozen=True)
class ImuConfig:
    """IMU rate, timing and the error models of its gyroscopes and accelerometers.

    delay_s: prior/initial IMU time delay (stamp minus physical time), delay_sigma_s its sigma.
    """

    rate_hz: float = 0.0  # 0 = measured from the stamps
    gyro: GyroConfig = field(default_factory=GyroConfig)
    accel: AccelConfig = field(default_factory=AccelConfig)
    estimate_scale: bool = True
    delay_s: float = 0.0
    delay_sigma_s: float = 0.01
    estimate_delay: bool = True


@dataclass(frozen=True)
class GnssFixedConfig:
    """An epoch is 'fixed' when status >= min_status and its horizontal sigma <= max_sigma_h (m)."""

    min_status: int = 2
    max_sigma_h: float = 0.15  # m


@dataclass(frozen=True)
class GnssFloatConfig:
    """An epoch is 'float' when not fixed and it reports a covariance with sigma <= max_sigma_h (m).

    weight scales the information of float epochs (0 drops them).
    """

    max_sigma_h: float = 0.5  # m
    weight: float = 0.1


@dataclass(frozen=True)
class GnssCovarianceConfig:
    """Fix covariances: sigmas below floor_sigma (m) are raised to it; the default sigmas (m) stand
    in for a fix without a usable covariance (type unknown, zero, NaN)."""

    floor_sigma: float = 0.005
    default_sigma_h: float = 0.02
    default_sigma_v: float = 0.04


@dataclass(frozen=True)
class RobustConfig:
    """Robust loss of a residual group: huber | cauchy | none, threshold in sigma units."""

    loss: str = "huber"
    threshold: float = 3.0


@dataclass(frozen=True)
class GnssCorrelatedConfig:
    """Time-correlated GNSS errors (estimation/residuals/gnss_bias.py).

    fraction of each epoch's variance is a first-order Gauss-Markov bias with correlation
    time time_s (s), on a spline of knots knot_spacing_s (s) apart; the rest is white;
    fraction 0 = white errors only.
    """

    fraction: float = 0.7
    time_s: float = 120.0
    knot_spacing_s: float = 5.0


@dataclass(frozen=True)
class GnssConfig:
    """GNSS classification and weighting.

    Epochs are 'fixed', 'float' or otherwise 'single' (one rule for the batch and the live
    engine: estimation.inertial.preprocess.classify_gnss); single epochs and status -1 are dropped.
    """

    fixed: GnssFixedConfig = field(default_factory=GnssFixedConfig)
    floating: GnssFloatConfig = field(default_factory=GnssFloatConfig)
    covariance: GnssCovarianceConfig = field(default_factory=GnssCovarianceConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    correlated: GnssCorrelatedConfig = field(default_factory=GnssCorrelatedConfig)
    holdout_every: int = 0  # cross-validation: every K-th used fix is kept out of the adjustment and compared with it (0 = off; --holdout-gnss)


@dataclass(frozen=True)
class PointTimeConfig:
    """Per-point time of the PointCloud2 messages."""

    convention: str = "auto"  # auto | relative_s | relative_ns | absolute_s | header
    field_name: str = ""  # the point field holding the time; empty = detect


@dataclass(frozen=True)
class SegmentsConfig:
    """Cutting the point stream into segments (one plane-feature extraction each)."""

    sweep: str = "half"  # half | full head rotation per segment
    static_window_s: float = 1.2  # s, segment length while the head does not rotate (or no encoder)
    min_rate_deg_s: float = 5.0  # deg/s, head rate below which the head counts as not rotating
    min_fraction: float = 0.25  # a sweep tail shorter than this fraction of a sweep joins the segment before
    max_gap_s: float = 0.5  # s, encoder gaps longer than this close a segment (static windows fill them)


@dataclass(frozen=True)
class FeaturesConfig:
    """Plane features per segment: an octree of cells from voxel down to min_voxel, a robust plane per cell."""

    voxel: float = 1.0  # m, seed neighbourhood size
    min_voxel: float = 0.25  # m, finest cell of the octree split (cells halve down to it)
    min_points: int = 30  # points per plane feature
    max_points: int = 200000  # per segment: denser segments are thinned evenly for plane features (the cloud keeps all)
    max_thickness: float = 0.02  # m, robust sigma normal to the plane
    inlier_sigma: float = 2.5  # inlier band of the robust refit, in robust sigmas
    min_ratio: float = 0.05  # minimum l2/l1 of a plane feature (rejects scan-line slivers)
    min_extent: float = 0.3  # minimum 2-D extent sqrt(12 l2) as a fraction of the cell size
    min_contrast: float = 0.8  # inliers / points within 3x the inlier band (rejects noisy volumes)
    max_incidence_deg: float = 80.0  # planes seen at a larger incidence angle are rejected
    min_solidity: float = 0.7  # fraction of inliers whose acquisition neighbour is an inlier too (rejects see-through fences); 0 = off


@dataclass(frozen=True)
class MatchingConfig:
    """Correspondences between plane features of different segments (object planes)."""

    max_angle_deg: float = 3.0  # deg, normal angle gate
    max_distance: float = 0.15  # m, distance gate
    local_distance: float = 0.03  # m, distance gate between features of one segment (same trajectory error)
    radius: float = 0.0  # m, kd-tree search radius between feature centres; 0 = 1.5 x features.voxel
    min_segments: int = 2  # object planes need features from at least this many segments


@dataclass(frozen=True)
class AdjustmentConfig:
    """Plane constraints of the joint GNSS/IMU/LiDAR adjustment (step 6, estimation/steps/joint.py).

    outer_iterations rounds of solve -> reject outliers (-> re-associate); the last round only
    solves, so 1 = a single solve without rejection.  round_max_iterations: LM iterations of
    the rounds before the last.  variance_components: after the first round, the root mean
    square of the inliers' whitened offset and tilt residuals scales the later rounds' sigmas
    of each component (reported as lidar.variance_factors).
    """

    reject_sigma: float = 5.0  # correspondences with a whitened residual above this are dropped between rounds
    robust_loss: str = "cauchy"  # huber | cauchy | none
    robust_threshold: float = 3.0  # in sigma units
    outer_iterations: int = 3
    round_max_iterations: int = 3
    variance_components: bool = False
    # after the first round, each component's variances times 1 + 2 sum(rho_k) of its whitened residuals'
    # autocorrelation along each object plane (estimation/precision/plane_correlation.py; measured in
    # docs/results.md "Honest sigmas over randomized seeds")
    correlation_inflation: bool = False
    reassociate_shift: float = 0.02  # m; re-associate when feature centres moved more (95th percentile) in a round; 0 = never
    max_extent: float = 8.0  # m; object planes are cut into cubes of this size; 0 = no cut


@dataclass(frozen=True)
class LidarConfig:
    """Point cloud handling, plane features and correspondences."""

    point_time: PointTimeConfig = field(default_factory=PointTimeConfig)
    min_range: float = 1.0  # m
    max_range: float = 80.0  # m
    beam_divergence: float = 0.35e-3  # rad, full angle
    segments: SegmentsConfig = field(default_factory=SegmentsConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    adjustment: AdjustmentConfig = field(default_factory=AdjustmentConfig)
    trajectory_sample_hz: float = 1000.0  # Hz, dense pose grid the points are georeferenced through
    # processes for the per-segment plane features (step 5) and the final cloud (step 7); the
    # parent reads the bag meanwhile (pipeline/workers.py); 1 = everything in one process
    workers: int = 2


@dataclass(frozen=True)
class PoseSigmaConfig:
    """Trajectory 1-sigma (trajectory.csv, SBET smrmsg, report): the spread of poses under
    samples draws of the posterior (relative standard error 1/sqrt(2 samples)), on a grid at
    rate_hz (Hz; interpolated to the output times); 0 samples = no trajectory sigma."""

    samples: int = 32
    rate_hz: float = 2.0


@dataclass(frozen=True)
class KalmanConfig:
    """Step 1: GNSS/INS Kalman filter and RTS smoother (estimation/inertial/kalman.py)."""

    alignment_window_s: float = 30.0  # s, span over which the heading hypotheses are scored
    heading_hypotheses: int = 24  # filters in the heading bank (evenly spaced); 1 = coarse heading only
    gate_chi2: float = 16.27  # NIS gate of GNSS epochs (chi-square, 3 dof, 99.9 %)
    max_rejections: int = 7  # consecutive down-weighted epochs (and at least 15 s) before a persistent offset of the fixes is accepted
    max_interval_s: float = 0.5  # s, longest prediction between filter nodes (outages are split)
    static_accel_std: float = 0.1  # m/s^2, RMS of the gyro-compensated accelerometer of a static start


@dataclass(frozen=True)
class SolverConfig:
    """Batch adjustment settings."""

    knot_spacing_s: float = 0.0  # s; 0 = IMU period
    bias_knot_spacing_s: float = 1.0  # s
    max_iterations: int = 20
    tolerance: float = 1.0e-6  # relative cost decrease to stop
    # absolute cost decrease (cost = chi^2 / 2) below which a step ends the iterations: 0.01 means
    # the correction still missed is ~0.14 sigma jointly over all unknowns; 0 = only `tolerance`
    min_cost_decrease: float = 0.01
    outer_iterations: int = 1  # steps 4-6 repetitions
    output_rate_hz: float = 200.0  # Hz, trajectory.tum sampling
    # white-noise smoothness priors on the splines (regularize the near-null modes of knots at the IMU rate)
    jerk_prior_density: float = 100.0  # m/s^3/sqrt(Hz); 0 = off
    angular_acceleration_prior_density: float = 10.0  # rad/s^2/sqrt(Hz); 0 = off
    max_bias_sigma_knots: int = 12  # bias knots (evenly spread) whose marginal 1-sigma is computed
    pose_sigma: PoseSigmaConfig = field(default_factory=PoseSigmaConfig)
    # s; covariances treat the slow directions (GNSS-held drifts, common shifts) exactly on a coarse
    # cubic B-spline of the trajectory at this spacing (estimation/solver/coarse_space.py)
    covariance_coarse_spacing_s: float = 0.25
    # steps 3 and 6: a calibration component whose posterior 1-sigma exceeds this fraction of its prior
    # 1-sigma is held at the prior (not observable from the run); 0 (or >= 1) = none held
    observable_max_sigma_ratio: float = 0.7
    # ... and whose posterior multiple correlation with the GNSS datum (the trajectory's mean position)
    # is at least this (a near-gauge direction: the antenna height); 0 = every weak component is held
    observable_min_datum_correlation: float = 0.9
    variance_components: bool = True  # steps 3 and 6: Helmert variance factors of gyro, accel, GNSS per fix class, plane offsets / tilts
    variance_component_iterations: int = 10  # at most this many re-solves with updated factors
    kalman: KalmanConfig = field(default_factory=KalmanConfig)


@dataclass(frozen=True)
class LiveAlignmentConfig:
    """Initial alignment of the live engine: a window of min_s..max_s (s), accepted when the
    heading 1-sigma is below max_heading_sigma_deg."""

    min_s: float = 3.0
    max_s: float = 30.0
    max_heading_sigma_deg: float = 2.0


@dataclass(frozen=True)
class LiveGnssConfig:
    """GNSS in the live engine: epochs with an innovation chi^2 (3 dof) above gate_chi2 are
    rejected; after reset_s (s) of rejections one is forced in; outage_s (s) without an
    accepted epoch = dead reckoning."""

    gate_chi2: float = 30.0
    reset_s: float = 3.0
    outage_s: float = 1.0


@dataclass(frozen=True)
class LivePathConfig:
    """/kls/path: every decimation-th published tf pose, at most max_poses poses."""

    decimation: int = 10
    max_poses: int = 5000


@dataclass(frozen=True)
class NhcConfig:
    """Vehicle motion constraints (wheeled platforms: car, bike; off for a backpack or a walker,
    whose base sways sideways and bobs up and down).

    enabled: at every keyframe with a known encoder angle and an estimated speed above
    min_speed_mps (m/s), the velocity of the point point_base (m, base_link axes, from the
    base_link origin on the head's axis) in base_link axes has zero lateral (y) and vertical
    (z) components, with 1-sigma sigma_lateral_mps and sigma_vertical_mps (m/s; > 0).  That
    point is the one that moves along the vehicle's x axis: the rear-axle centre of a car, the
    rear wheel's contact point of a bike; elsewhere the yaw rate makes a lateral velocity.  The
    sigmas cover side slip, suspension motion (dive, bounce) and the yaw/roll-rate terms of a
    mis-measured point_base.  The velocity of the imu origin (on the rotating head,
    extrinsics.l_base_imu off the axis) is converted with the measured body rate.
    """

    enabled: bool = False
    sigma_lateral_mps: float = 0.1
    sigma_vertical_mps: float = 0.1
    min_speed_mps: float = 0.5
    point_base: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass(frozen=True)
class LiveConfig:
    """Sliding-window smoother (kls_fusion.live.engine) and the fusion node.

    Keyframes sit at GNSS epochs (at most keyframe_rate_hz; without GNSS one every
    1/keyframe_rate_hz); lag_s is the smoother window.  reorder_buffer_s: GNSS waits until
    the IMU is that much later, older IMU samples are inserted in order.  The smoother uses
    the imu.* noise densities times noise_inflation and the bias random walks times
    bias_random_walk_factor (unmodelled scale/temperature effects; also keeps GTSAM's
    Cholesky well conditioned).  estimate_imu_timing: IMU delay and gyro-z scale from the
    head's reversals (encoder).  restart_keyframes: restart the smoother from its marginal
    every N keyframes (0 = only when needed); max_factor_slots: restart when its graph holds
    more factor slots.  Node: odometry per IMU sample, /tf at publish_rate_hz (0 = per
    sample), diagnostics at diagnostics_rate_hz.
    """

    lag_s: float = 5.0
    keyframe_rate_hz: float = 7.0
    reorder_buffer_s: float = 0.2
    publish_rate_hz: float = 50.0
    noise_inflation: float = 1.5
    bias_random_walk_factor: float = 2.0
    alignment: LiveAlignmentConfig = field(default_factory=LiveAlignmentConfig)
    gnss: LiveGnssConfig = field(default_factory=LiveGnssConfig)
    estimate_imu_timing: bool = True
    restart_keyframes: int = 0
    max_factor_slots: int = 5000
    path: LivePathConfig = field(default_factory=LivePathConfig)
    diagnostics_rate_hz: float = 1.0
    nhc: NhcConfig = field(default_factory=NhcConfig)
    max_time_jump_s: float = 1.0  # s; IMU stamps jumping forward by more (gap or clock jump) reset the live engine


@dataclass(frozen=True)
class StandstillConfig:
    """Standstill detection and zero-velocity updates (kls_fusion.estimation.inertial.standstill).

    enabled: detect the intervals the vehicle stood still (IMU with the head's rotation removed by the
    encoder, GNSS speed) and constrain them in steps 2, 3 and 6 and in the live smoother.  Detection
    per window_s (s): RMS of the base rate below rate_threshold (rad/s), SD of |specific force| below
    accel_threshold (m/s^2), GNSS horizontal speed across the run below speed_threshold (m/s); runs
    shorter than min_duration_s (s) are dropped and margin_s (s) is trimmed off each end.  Inside an
    interval: the base's velocity is N(0, zupt_sigma^2) (m/s, per axis), at sample_hz (Hz) in steps 3
    and 6 and at every filter node in step 2; steps 3 and 6 estimate extrinsics.l_base_imu with the
    1-sigma l_base_imu_sigma (m; 0 = held) from it.
    """

    enabled: bool = False
    window_s: float = 1.0
    rate_threshold: float = 0.01
    accel_threshold: float = 0.08
    speed_threshold: float = 0.05
    min_duration_s: float = 2.0
    margin_s: float = 0.5
    zupt_sigma: float = 0.003
    l_base_imu_sigma: float = 0.005
    sample_hz: float = 20.0


@dataclass(frozen=True)
class SplitConfig:
    """Recorder splits: a new rosbag2 after size_mb (MB) or duration_s (s)."""

    size_mb: float = 2048.0
    duration_s: float = 600.0


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder node (kls_fusion.nodes.recorder_node).

    topics: empty = the four input topics; an entry is a topic name (type known for the
    input and live output topics) or ``name:pkg/msg/Type``.  A session folder
    output_dir/kls_<UTC time>/ holds one rosbag2 (MCAP) per split.  flush_interval_s: the
    open split is flushed (chunk closed, fsync) this often, which bounds what a hard kill
    loses (``kls-fusion repair`` recovers the rest).  Recording stops when the disk has less
    than min_free_space_mb free.  reliable: subscribe reliably (only matches reliable
    publishers) instead of best effort.  process_on_stop: start ``kls-fusion process`` on
    each split when the recorder stops.
    """

    output_dir: str = "recordings"
    topics: list[str] = field(default_factory=list)  # empty = the four input topics
    split: SplitConfig = field(default_factory=SplitConfig)
    min_free_space_mb: float = 1024.0
    process_on_stop: bool = False
    flush_interval_s: float = 1.0
    reliable: bool = False


@dataclass(frozen=True)
class MaxGapConfig:
    """Per topic, the longest stretch without usable data (s; 0 = no limit)."""

    imu_s: float = 1.0  # the estimators bridge at most this
    gnss_s: float = 300.0  # the IMU dead-reckons through a GNSS outage
    encoder_s: float = 10.0
    points_s: float = 10.0


@dataclass(frozen=True)
class InputsConfig:
    """Input checks of the bag's sensor streams (kls_fusion.io.input_checks).

    Per topic, header stamps that go back by more than max_backward_s, or jump ahead of the
    bag's log time by more than clock_jump_s, are a time fault; so is a stretch without usable
    data longer than the topic's ``max_gap`` (0 = no limit).  A fault ends ``process`` with the
    topic, the time and the size of the jump.  Isolated bad samples and messages (non-finite
    values, malformed messages) are dropped and reported with their times; more than
    max_bad_fraction of a topic refuses the bag.
    """

    max_backward_s: float = 0.05  # s; smaller steps back are reordering: sorted and reported
    # s; a header stamp step that exceeds the log-time step by more than this is a jump of the sensor
    # clock; 0 = off (for bags whose log times are not receive times)
    clock_jump_s: float = 1.0
    max_gap: MaxGapConfig = field(default_factory=MaxGapConfig)
    max_bad_fraction: float = 0.05  # of a topic's samples / messages dropped as unusable


@dataclass(frozen=True)
class RosConfig:
    """ROS 2 interface of the nodes (REP-105 frames, TF, queues, output topics).

    Frames: map_frame (ENU at the datum), odom_frame (continuous, drifting; "" = none: TF
    map -> base_link), base_link_frame (the vehicle), imu_frame (on the rotating head),
    scanner_frame and gnss_frame (fixed on the head, on /tf_static from the extrinsics).
    publish_tf: broadcast map -> odom -> base_link and base_link -> imu on /tf (off when
    another node owns them).  odometry_child: the Odometry's child frame, base_link or imu.  imu_queue_depth: IMU subscription queue, messages (default 2 s at 400 Hz).
    Output topics without a leading '/' are relative to the node's namespace.
    """

    map_frame: str = "map"
    odom_frame: str = "odom"
    base_link_frame: str = "base_link"
    imu_frame: str = "imu"
    scanner_frame: str = "scanner"
    gnss_frame: str = "gnss"
    publish_tf: bool = True
    odometry_child: str = "base_link"  # base_link or imu
    imu_queue_depth: int = 800  # messages; 2 s at 400 Hz
    odometry_topic: str = "kls/odometry"
    path_topic: str = "kls/path"
    fix_topic: str = "kls/fix"  # fused sensor_msgs/NavSatFix of base_link
    datum_topic: str = "kls/datum"  # the map origin, latched (sensor_msgs/NavSatFix)


@dataclass(frozen=True)
class ControlConfig:
    """Ground control in step 6 (docs/control.md; pipeline/control_input.py, estimation/steps/joint_control.py).

    file: control items (.csv / .geojson: io/control.py) or a static reference scan (.las / .laz / .ply,
    segmented into control surfaces); "" = no control.  crs: the file's CRS ("" = the GeoJSON's own or the
    map frame).  check_ids: items held out as check items (only evaluated); check_every: in addition every
    k-th item (file order, 0 = none).  Matching of plane features to control surfaces: max_angle_deg,
    max_distance (m, along the normal), margin (m, beyond the outline); a surface with fewer than
    min_features matched features is reported unmatched and not used.  sigma_floor: least 1-sigma (m) of a
    surface along its normal.  scan_pose: the static scan's pose in the control CRS (x, y, z m, roll, pitch,
    yaw deg; empty = points already in that CRS); scan_min_points / scan_max_rms (m): a segmented scan
    plane's least point count and largest RMS off the plane.
    """

    file: str = ""
    crs: str = ""
    check_ids: list[str] = field(default_factory=list)
    check_every: int = 0
    max_angle_deg: float = 3.0
    max_distance: float = 0.15
    margin: float = 0.1
    min_features: int = 2
    sigma_floor: float = 0.001
    scan_pose: list[float] = field(default_factory=list)
    scan_min_points: int = 200
    scan_max_rms: float = 0.01


@dataclass(frozen=True)
class Config:
    """The whole configuration."""

    topics: TopicsConfig = field(default_factory=TopicsConfig)
    frame: FrameConfig = field(default_factory=FrameConfig)
    extrinsics: ExtrinsicsConfig = field(default_factory=ExtrinsicsConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    live: LiveConfig = field(default_factory=LiveConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    standstill: StandstillConfig = field(default_factory=StandstillConfig)
    control: ControlConfig = field(default_factory=ControlConfig)


# fixed list lengths; every other list is free length
_LIST_LENGTHS = {
    "frame.origin_lla": (0, 3),
    "extrinsics.l_gnss": (3,),
    "extrinsics.l_scanner": (3,),
    "extrinsics.boresight_rpy_deg": (3,),
    "extrinsics.l_base_imu": (3,),
    "extrinsics.axis_tilt_deg": (2,),
    "imu.gyro.scale_prior_ppm": (3,),
    "imu.gyro.scale_prior_sigma_ppm": (0, 3),
    "imu.gyro.bias_prior": (3,),
    "imu.gyro.bias_prior_sigma": (0, 3),
    "live.nhc.point_base": (3,),
    "control.scan_pose": (0, 6),
}
_CHOICES = {
    "gnss.robust.loss": ("huber", "cauchy", "none"),
    "lidar.adjustment.robust_loss": ("huber", "cauchy", "none"),
    "lidar.point_time.convention": ("auto", "relative_s", "relative_ns", "absolute_s", "header"),
    "lidar.segments.sweep": ("half", "full"),
    "ros.odometry_child": ("base_link", "imu"),
    "frame.trajectory_frame": ("imu", "base_link"),
}
_POSITIVE = {"extrinsics.axis_tilt_sigma_deg", "live.nhc.sigma_lateral_mps", "live.nhc.sigma_vertical_mps", "lidar.workers",
             "gnss.correlated.time_s", "gnss.correlated.knot_spacing_s", "solver.pose_sigma.rate_hz",
             "solver.covariance_coarse_spacing_s",
             # rates, intervals and limits without a documented meaning of 0
             "solver.output_rate_hz", "solver.bias_knot_spacing_s", "solver.kalman.max_interval_s",
             "solver.kalman.alignment_window_s", "solver.kalman.gate_chi2", "solver.kalman.heading_hypotheses",
             "solver.max_iterations", "solver.outer_iterations", "lidar.trajectory_sample_hz",
             "lidar.max_range", "lidar.features.voxel", "lidar.features.min_voxel", "lidar.features.min_points",
             "lidar.segments.static_window_s", "lidar.adjustment.outer_iterations",
             "lidar.adjustment.round_max_iterations", "lidar.features.max_points", "lidar.matching.max_distance",
             "lidar.matching.max_angle_deg", "imu.gyro.saturation", "imu.accel.saturation",
             "gnss.fixed.max_sigma_h", "gnss.floating.max_sigma_h", "gnss.covariance.default_sigma_h",
             "gnss.covariance.default_sigma_v", "live.keyframe_rate_hz", "live.lag_s", "live.alignment.max_s",
             "live.max_factor_slots", "live.path.decimation", "recorder.split.size_mb",
             "recorder.split.duration_s", "ros.imu_queue_depth",
             "standstill.window_s", "standstill.rate_threshold", "standstill.accel_threshold",
             "standstill.speed_threshold", "standstill.min_duration_s", "standstill.zupt_sigma",
             "standstill.sample_hz", "control.max_angle_deg", "control.max_distance",
             "control.min_features", "control.sigma_floor", "control.scan_min_points", "control.scan_max_rms"}  # > 0
_UNIT_INTERVAL = {"gnss.correlated.fraction", "inputs.max_bad_fraction"}  # in [0, 1)
# sections whose defaults describe no real system: a file without them is loaded with a warning
# naming what is assumed (lever arms and mounting angles, the map origin, the IMU error model)
_ASSUMED_SECTIONS = {
    "extrinsics": ("l_gnss", "l_scanner", "boresight_rpy_deg"),
    "frame": ("origin_lla", "output_crs"),
    "imu": ("gyro.noise_density", "accel.noise_density", "gyro.bias_instability", "accel.bias_instability"),
}
_NON_NEGATIVE = {"live.nhc.min_speed_mps", "solver.pose_sigma.samples", "control.check_every", "control.margin"}  # >= 0, beside the suffixes below
_NON_NEGATIVE_SUFFIXES = ("_sigma", "_density", "_random_walk", "_instability", "_ppm", "_hz", "_s", "_mb")


def _convert(key: str, value: Any, annotation: Any) -> Any:
    origin = typing.get_origin(annotation)
    if set(typing.get_args(annotation)) == {int, str}:  # an EPSG code or a CRS string
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ConfigError(f"config key '{key}': expected an integer or a string, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}': expected true/false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{key}': expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"config key '{key}': expected a finite number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}': expected a string, got {value!r}")
        return value
    if origin is list:
        (item,) = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}': expected a list, got {value!r}")
        items = [_convert(f"{key}[{i}]", v, item) for i, v in enumerate(value)]
        lengths = _LIST_LENGTHS.get(key)
        if lengths is not None and len(items) not in lengths:
            want = " or ".join(str(n) for n in lengths)
            raise ConfigError(f"config key '{key}': expected {want} numbers, got {len(items)}: {value!r}")
        return items
    raise ConfigError(f"config key '{key}': unsupported type {annotation!r}")  # pragma: no cover


# keys of earlier versions that no longer do anything: accepted with a warning so that older files load
RETIRED_KEYS = {
    "lidar.range_noise": "the plane features' covariances come from their own points' scatter (PCA) and the "
                         "laser footprint, not from a stated range noise",
    "lidar.output_voxel": "the final cloud keeps every point (thin it downstream, e.g. in CloudCompare or PDAL)",
}
# flat keys of earlier versions and their place in the sections: loaded with a warning naming the new key
LEGACY_KEYS = {
    **{f"imu.gyro_{k}": f"imu.gyro.{k}" for k in (
        "noise_density", "bias_random_walk", "bias_instability", "turn_on_bias_sigma", "scale_sigma_ppm",
        "saturation")},
    "imu.gyro_scale_prior_ppm": "imu.gyro.scale_prior_ppm",
    "imu.gyro_scale_prior_sigma_ppm": "imu.gyro.scale_prior_sigma_ppm",
    "imu.gyro_bias_prior": "imu.gyro.bias_prior",
    "imu.gyro_bias_prior_sigma": "imu.gyro.bias_prior_sigma",
    **{f"imu.accel_{k}": f"imu.accel.{k}" for k in (
        "noise_density", "bias_random_walk", "bias_instability", "turn_on_bias_sigma", "scale_sigma_ppm",
        "saturation")},
    "gnss.fixed_min_status": "gnss.fixed.min_status",
    "gnss.fixed_max_sigma_h": "gnss.fixed.max_sigma_h",
    "gnss.float_max_sigma_h": "gnss.floating.max_sigma_h",
    "gnss.float_weight": "gnss.floating.weight",
    "gnss.cov_floor_sigma": "gnss.covariance.floor_sigma",
    "gnss.default_sigma_h": "gnss.covariance.default_sigma_h",
    "gnss.default_sigma_v": "gnss.covariance.default_sigma_v",
    "gnss.robust_loss": "gnss.robust.loss",
    "gnss.robust_threshold": "gnss.robust.threshold",
    "gnss.correlated_fraction": "gnss.correlated.fraction",
    "gnss.correlation_time_s": "gnss.correlated.time_s",
    "gnss.bias_knot_spacing_s": "gnss.correlated.knot_spacing_s",
    "lidar.time_convention": "lidar.point_time.convention",
    "lidar.time_field": "lidar.point_time.field_name",
    "lidar.segment": "lidar.segments.sweep",
    **{f"lidar.segment_{k}": f"lidar.segments.{k}" for k in (
        "static_window_s", "min_rate_deg_s", "min_fraction", "max_gap_s")},
    **{f"lidar.feature_{k}": f"lidar.features.{k}" for k in (
        "voxel", "min_voxel", "min_points", "max_points", "max_thickness", "inlier_sigma", "min_ratio",
        "min_extent", "min_contrast", "max_incidence_deg", "min_solidity")},
    **{f"lidar.match_{k}": f"lidar.matching.{k}" for k in (
        "max_angle_deg", "max_distance", "local_distance", "radius", "min_segments")},
    **{f"lidar.plane_{k}": f"lidar.adjustment.{k}" for k in (
        "reject_sigma", "robust_loss", "robust_threshold", "outer_iterations", "round_max_iterations",
        "variance_components", "reassociate_shift", "max_extent")},
    "solver.pose_sigma_samples": "solver.pose_sigma.samples",
    "solver.pose_sigma_rate_hz": "solver.pose_sigma.rate_hz",
    **{f"solver.kf_{k}": f"solver.kalman.{k}" for k in (
        "alignment_window_s", "heading_hypotheses", "gate_chi2", "max_rejections", "max_interval_s",
        "static_accel_std")},
    "live.init_min_s": "live.alignment.min_s",
    "live.init_max_s": "live.alignment.max_s",
    "live.init_max_heading_sigma_deg": "live.alignment.max_heading_sigma_deg",
    "live.gnss_gate_chi2": "live.gnss.gate_chi2",
    "live.gnss_reset_s": "live.gnss.reset_s",
    "live.outage_s": "live.gnss.outage_s",
    "live.path_decimation": "live.path.decimation",
    "live.path_max_poses": "live.path.max_poses",
    **{f"live.nhc_{k}": f"live.nhc.{k}" for k in (
        "enabled", "sigma_lateral_mps", "sigma_vertical_mps", "min_speed_mps", "point_base")},
    "recorder.split_size_mb": "recorder.split.size_mb",
    "recorder.split_duration_s": "recorder.split.duration_s",
    **{f"inputs.{k}_max_gap_s": f"inputs.max_gap.{k}_s" for k in ("imu", "gnss", "encoder", "points")},
}


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and dataclasses.is_dataclass(annotation)


def leaf_fields(cls: type, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, type) of every leaf field of the dataclass ``cls`` (subsections recursed)."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if _is_section(hints[f.name]):
            yield from leaf_fields(hints[f.name], f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, hints[f.name]


def get_key(cfg: Any, key: str) -> Any:
    """The value at the dotted ``key`` of ``cfg`` (``get_key(cfg, "lidar.features.voxel")``)."""
    for name in key.split("."):
        cfg = getattr(cfg, name)
    return cfg


def flat_parameters(cfg: Any) -> dict[str, Any]:
    """{dotted key: value} of every leaf of ``cfg`` (the ROS 2 parameter names)."""
    return {key: get_key(cfg, key) for key, _ in leaf_fields(type(cfg))}


def _nest(data: Any, prefix: str) -> Any:
    """``data`` with dotted keys (``features.voxel: 1``, as ROS 2 parameter files allow) nested."""
    if not isinstance(data, dict) or not any(isinstance(k, str) and "." in k for k in data):
        return data
    out: dict[Any, Any] = {}
    for name, value in data.items():
        head, _, tail = name.partition(".") if isinstance(name, str) else (name, "", "")
        if not tail:
            if head in out and (isinstance(out[head], dict) and isinstance(value, dict)):
                out[head] = _merge(out[head], value, f"{prefix}{head}.")
            elif head in out:
                raise ConfigError(f"config key '{prefix}{head}' is given twice (nested and dotted)")
            else:
                out[head] = value
            continue
        inner = out.setdefault(head, {})
        if not isinstance(inner, dict):
            raise ConfigError(f"config key '{prefix}{head}' is given twice (a value and '{prefix}{name}')")
        out[head] = _merge(inner, {tail: value}, f"{prefix}{head}.")
    return out


def _merge(base: dict[Any, Any], extra: dict[Any, Any], prefix: str) -> dict[Any, Any]:
    """``base`` updated by ``extra`` (nested, dotted keys allowed); a leaf given by both is an error."""
    out = dict(base)
    for name, value in _nest(extra, prefix).items():
        if name not in out:
            out[name] = value
        elif isinstance(out[name], dict) and isinstance(value, dict):
            out[name] = _merge(_nest(out[name], f"{prefix}{name}."), value, f"{prefix}{name}.")
        else:
            raise ConfigError(f"config key '{prefix}{name}' is given twice")
    return out


def _update(base: dict[str, Any], values: Any, prefix: str) -> dict[str, Any]:
    """``base`` (a full section dict) with the leaves of ``values`` (nested or dotted) replaced."""
    if not isinstance(values, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.')}': expected a mapping, got {values!r}")
    out = dict(base)
    for name, value in _nest(values, prefix).items():
        if isinstance(value, dict) and isinstance(out.get(name), dict):
            out[name] = _update(out[name], value, f"{prefix}{name}.")
        else:
            out[name] = value
    return out


def migrate_legacy(params: Any) -> Any:
    """The parameter dict with the flat keys of :data:`LEGACY_KEYS` moved to their sections
    (a warning per key naming its new place); giving a key in both forms is an error."""
    params = _nest(params, "")
    if not isinstance(params, dict):
        return params
    out = dict(params)
    for section, values in params.items():
        if not isinstance(values, dict):
            continue
        values = _nest(values, f"{section}.")
        moved = {name: LEGACY_KEYS[f"{section}.{name}"] for name in values if f"{section}.{name}" in LEGACY_KEYS}
        if not moved:
            out[section] = values
            continue
        kept = {k: v for k, v in values.items() if k not in moved}
        for name, new in moved.items():
            old = f"{section}.{name}"
            warnings.warn(f"config key '{old}' is now '{new}'", stacklevel=3)
            group, leaf = new.split(".")[1:-1], new.rsplit(".", 1)[1]
            inner = kept
            for part in group:
                nxt = inner.get(part, {})
                if not isinstance(nxt, dict):
                    raise ConfigError(f"config key '{section}.{part}': expected a mapping, got {nxt!r}")
                inner[part] = nxt = dict(nxt)
                inner = nxt
            if leaf in inner:
                raise ConfigError(f"config key '{old}' and its new name '{new}' are both given: keep '{new}'")
            inner[leaf] = values[name]
        out[section] = kept
    return out


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or ROOT_KEY}': expected a mapping, got {data!r}")
    data = _nest(data, prefix)
    for name in [n for n in data if prefix + str(n) in RETIRED_KEYS]:
        warnings.warn(f"config key '{prefix}{name}' is not used and was ignored: {RETIRED_KEYS[prefix + name]}",
                      stacklevel=2)
        data = {k: v for k, v in data.items() if k != name}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names, key=str)
    if unknown:
        key = f"{prefix}{unknown[0]}"
        if key in LEGACY_KEYS:
            raise ConfigError(f"unknown config key '{key}': it is now '{LEGACY_KEYS[key]}'")
        raise ConfigError(f"unknown config key '{key}' (known in this section: {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = prefix + f.name
        ann = hints[f.name]
        if _is_section(ann):
            kwargs[f.name] = _build(ann, data[f.name], key + ".")
        else:
            value = _convert(key, data[f.name], ann)
            kwargs[f.name] = value
            _check_value(key, value)
    return cls(**kwargs)


def _check_value(key: str, value: Any) -> None:
    if key in _CHOICES and value not in _CHOICES[key]:
        raise ConfigError(f"config key '{key}': expected one of {', '.join(_CHOICES[key])}, got {value!r}")
    non_negative = key.endswith(_NON_NEGATIVE_SUFFIXES) or key in _NON_NEGATIVE
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if number and non_negative and value < 0 and key != "imu.delay_s":
        raise ConfigError(f"config key '{key}': must not be negative, got {value!r}")
    if key in _POSITIVE and not value > 0:
        raise ConfigError(f"config key '{key}': must be positive, got {value!r}")
    if key in _UNIT_INTERVAL and not 0.0 <= value < 1.0:
        raise ConfigError(f"config key '{key}': must be in [0, 1), got {value!r}")


def _assumed(name: str, section: Any) -> str:
    values = ", ".join(f"{k} {get_key(section, k)!r}" for k in _ASSUMED_SECTIONS[name])
    if name == "frame":
        values += " (the map origin is the first RTK-fixed fix, clouds in map ENU)"
    return values


def missing_section_warnings(data: Any) -> list[str]:
    """Warnings for the sections of :data:`_ASSUMED_SECTIONS` that ``data`` (the parameter dict) lacks."""
    data = _nest(data, "") if isinstance(data, dict) else {}
    defaults = Config()
    return [f"config has no {name} section: assuming {_assumed(name, getattr(defaults, name))}"
            for name in _ASSUMED_SECTIONS if name not in data]


def _check_head(ext: ExtrinsicsConfig) -> None:
    """The head and mounting keys: the encoder sense, the scanner axes, and a boresight holding a 90 deg
    axis permutation (loaded as before, with a warning saying how to write it as axes + small angles)."""
    import numpy as np

    from kls_fusion.geometry.head import scanner_axes_matrix, split_boresight

    if ext.encoder_sense not in (1, -1):
        raise ConfigError(f"config key 'extrinsics.encoder_sense': must be 1 or -1, got {ext.encoder_sense!r}")
    try:
        scanner_axes_matrix(ext.scanner_axes)
    except ValueError as exc:
        raise ConfigError(f"config key 'extrinsics.scanner_axes': {exc}") from None
    if any(abs(float(a)) > 45.0 for a in ext.boresight_rpy_deg):
        A_b, small = split_boresight(list(ext.boresight_rpy_deg))
        A = scanner_axes_matrix(ext.scanner_axes) @ A_b
        axes = ",".join(("-" if A[int(np.argmax(np.abs(A[:, c]))), c] < 0 else "") + "xyz"[int(np.argmax(np.abs(A[:, c])))]
                        for c in range(3))
        warnings.warn(f"config key 'extrinsics.boresight_rpy_deg' {list(ext.boresight_rpy_deg)} holds a nominal "
                      f"axis rotation: write it as 'extrinsics.scanner_axes: \"{axes}\"' and 'boresight_rpy_deg: "
                      f"{[round(float(v), 6) for v in small]}' (the same mounting; the estimated boresight stays small)",
                      UserWarning, stacklevel=4)


# (lower, upper): the first key's value is at most the second's (lidar.min_range strictly below)
ORDERED_KEYS = (
    ("lidar.min_range", "lidar.max_range"),
    ("lidar.features.min_voxel", "lidar.features.voxel"),
    ("live.alignment.min_s", "live.alignment.max_s"),
    ("gnss.fixed.max_sigma_h", "gnss.floating.max_sigma_h"),
)


def check_config(cfg: Config) -> None:
    """Checks across keys (ConfigError naming the keys): range limits, time windows, thresholds, CRS."""
    lat = cfg.frame.origin_lla
    if lat and not (-90.0 <= lat[0] <= 90.0 and -180.0 <= lat[1] <= 180.0):
        raise ConfigError(f"config key 'frame.origin_lla': latitude/longitude out of range: {lat!r}")
    _check_head(cfg.extrinsics)
    pairs = [(key_lo, get_key(cfg, key_lo), key_hi, get_key(cfg, key_hi)) for key_lo, key_hi in ORDERED_KEYS]
    for key_lo, lo, key_hi, hi in pairs:
        strict = key_lo == "lidar.min_range"
        if lo > hi or (strict and lo == hi):
            relation = "below" if strict else "at most"
            raise ConfigError(f"config key '{key_lo}' ({lo!r}) must be {relation} '{key_hi}' ({hi!r})")
    if cfg.frame.output_crs:
        check_crs(cfg.frame.output_crs)


def check_crs(value: int | str, key: str = "frame.output_crs") -> None:
    """ConfigError naming ``key`` unless ``value`` is 0 (map ENU) or a projected / compound CRS in metres
    that pyproj knows (an EPSG code or a CRS string; :func:`kls_fusion.io.crs.check_output_crs`)."""
    from kls_fusion.io.crs import check_output_crs

    check_output_crs(value, key)


def config_from_dict(data: Any) -> Config:
    """Config from the parsed YAML (with or without the ``kls_fusion/ros__parameters`` wrapper).

    Keys may be nested or dotted (``lidar: {features.voxel: 0.5}``, ``lidar.features.voxel: 0.5``,
    the names ROS 2 flattens parameters to); the flat keys of :data:`LEGACY_KEYS` load with a
    warning naming their new place."""
    from kls_fusion.io.ros_params import node_parameters

    if isinstance(data, dict) and ROOT_KEY in data:
        node = data[ROOT_KEY]
        if not isinstance(node, dict) or PARAMS_KEY not in node:
            raise ConfigError(f"config key '{ROOT_KEY}': expected '{PARAMS_KEY}' under it")
    data, _ros_reserved = node_parameters(data)  # '/**', '/ns/node' keys, dotted names; use_sim_time apart
    cfg: Config = _build(Config, migrate_legacy(data), "")
    check_config(cfg)
    return cfg


def load_config(path: str | Path | None) -> Config:
    """Load and validate a parameter YAML; ``None`` gives the defaults."""
    import yaml

    if path is None:
        return Config()
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory, not a parameter YAML")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path} is not a text (UTF-8) file: byte {exc.start} is "
                          f"0x{raw[exc.start]:02x}; expected a ROS 2 parameter YAML") from None
    if "\x00" in text:
        raise ConfigError(f"config file {path} holds NUL bytes (a binary file?); expected a ROS 2 parameter YAML")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from exc
    from kls_fusion.io.ros_params import node_parameters

    params = node_parameters(data)[0] if isinstance(data, dict) else data
    if params is None or params == {}:
        raise ConfigError(
            f"config file {path} sets nothing (empty, or '{ROOT_KEY}: {PARAMS_KEY}:' without keys); its defaults "
            "describe no real system (lever arms, mounting, IMU noise): start from config/vz600i_car.yaml or "
            "give no --config where the defaults are meant"
        )
    try:
        cfg = config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    for text in missing_section_warnings(params):
        warnings.warn(f"{path}: {text}", stacklevel=2)
    return cfg


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """The ROS 2 parameter layout of ``cfg``."""
    return {ROOT_KEY: {PARAMS_KEY: dataclasses.asdict(cfg)}}


def dump_config(cfg: Config, path: str | Path) -> None:
    """Write ``cfg`` as a ROS 2 parameter YAML that :func:`load_config` reads back."""
    import yaml

    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def replace(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``cfg`` with fields of sections replaced, nested or dotted:
    ``replace(cfg, imu={"delay_s": 0.003}, lidar={"features.voxel": 0.5})``."""
    out = cfg
    for name, values in sections.items():
        section = getattr(out, name)
        merged = _update(dataclasses.asdict(section), values, name + ".")
        out = dataclasses.replace(out, **{name: _build(type(section), merged, name + ".")})
    check_config(out)
    return out
