"""The one configuration: a ROS 2 parameter YAML ``kls_fusion: ros__parameters: {...}``.

Sections are frozen dataclasses with defaults.  :func:`load_config` validates names,
types and shapes and names the offending key (``imu.gyro_noise_density``) on error;
:func:`dump_config` writes the effective configuration back in the same layout, so
every output folder carries the config that produced it.  Units are in the field names'
docs: SI units throughout (m, s, rad/s, m/s^2) except where a name says ``_deg`` or ``_ppm``.
"""
from __future__ import annotations

import dataclasses
import math
import typing
import warnings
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


@dataclass(frozen=True)
class ExtrinsicsConfig:
    """Mounting: x_imu = M_s x_scanner + l_s (l_s in imu axes); antenna at l_g in imu axes.

    ``boresight_rpy_deg`` gives M_s = Rz(yaw) Ry(pitch) Rx(roll).  The head angle from the
    encoder relates base_link to imu: R_base_imu = Rz(angle + encoder_offset_deg).
    ``*_sigma`` are the prior 1-sigma of the nominal values when estimated.
    """

    l_gnss: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.3])
    l_gnss_sigma: float = 0.05
    estimate_l_gnss: bool = True
    l_scanner: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.1])
    l_scanner_sigma: float = 0.005  # m, prior of the mount's lever arm (a surveyed or manufacturer's value); along the head axis the planes hardly see it
    estimate_l_scanner: bool = True
    boresight_rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    boresight_sigma_deg: float = 0.5
    estimate_boresight: bool = True
    encoder_offset_deg: float = 0.0
    l_base_imu: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # imu origin from the base origin on the head's axis, imu axes (fixed on the head)


@dataclass(frozen=True)
class ImuConfig:
    """IMU error model as Allan-variance parameters (IEEE 952), plus calibration priors.

    gyro_noise_density: angle random walk N, rad/s/sqrt(Hz); accel_noise_density: velocity
    random walk, m/s^2/sqrt(Hz); *_bias_random_walk: rate random walk K, rad/s^2/sqrt(Hz) and
    m/s^3/sqrt(Hz); *_bias_instability: B, rad/s and m/s^2; *_turn_on_bias_sigma: prior
    1-sigma of the initial bias; *_scale_sigma_ppm: prior 1-sigma of the scale factors;
    delay_s: prior/initial IMU time delay (stamp minus physical time), delay_sigma_s its sigma.
    """

    rate_hz: float = 0.0  # 0 = measured from the stamps
    gyro_noise_density: float = 1.0e-4
    accel_noise_density: float = 1.0e-3
    gyro_bias_random_walk: float = 2.0e-6
    accel_bias_random_walk: float = 2.0e-5
    gyro_bias_instability: float = 2.0e-5
    accel_bias_instability: float = 2.0e-4
    gyro_turn_on_bias_sigma: float = 5.0e-3
    accel_turn_on_bias_sigma: float = 5.0e-2
    gyro_scale_sigma_ppm: float = 1000.0
    accel_scale_sigma_ppm: float = 1000.0
    estimate_scale: bool = True
    delay_s: float = 0.0
    delay_sigma_s: float = 0.01
    estimate_delay: bool = True
    # priors from `kls-fusion calibrate` (rotating head) per gyro axis x, y, z; empty sigma
    # lists mean gyro_scale_sigma_ppm / gyro_turn_on_bias_sigma for every axis
    gyro_scale_prior_ppm: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # prior mean of S, ppm
    gyro_scale_prior_sigma_ppm: list[float] = field(default_factory=list)  # prior 1-sigma of S, ppm
    gyro_bias_prior: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # prior mean turn-on bias, rad/s
    gyro_bias_prior_sigma: list[float] = field(default_factory=list)  # its 1-sigma, rad/s
    gyro_saturation: float = 8.7  # rad/s; samples at or above are dropped
    accel_saturation: float = 78.0  # m/s^2


@dataclass(frozen=True)
class GnssConfig:
    """GNSS classification and weighting.

    An epoch is 'fixed' when status >= fixed_min_status and horizontal sigma <=
    fixed_max_sigma_h (m; a generous limit: the status decides for a receiver reporting 5-10 cm);
    'float' when it reports a covariance with sigma <= float_max_sigma_h; otherwise 'single'
    (one rule for the batch and the live engine: estimation.preprocess.classify_gnss).
    float_weight scales the information of float epochs (0 drops them); single epochs and
    status -1 are dropped.  Covariances with a sigma below cov_floor_sigma (m) are raised to it.
    """

    fixed_min_status: int = 2
    fixed_max_sigma_h: float = 0.15  # generous: the status decides for fixed receivers reporting 5-10 cm
    float_max_sigma_h: float = 0.5
    float_weight: float = 0.1
    cov_floor_sigma: float = 0.005
    default_sigma_h: float = 0.02  # used when a fix has no usable covariance (type unknown, zero, NaN)
    default_sigma_v: float = 0.04
    robust_loss: str = "huber"  # huber | cauchy | none
    robust_threshold: float = 3.0  # in sigma units
    # time-correlated errors (estimation/gnss_bias.py): this fraction of each epoch's variance is a
    # first-order Gauss-Markov bias with this correlation time, the rest white; 0 = white errors only.
    # RTK errors are mostly slowly varying (multipath, residual atmosphere); the planes can then tie
    # together passes of a place minutes apart
    correlated_fraction: float = 0.7
    correlation_time_s: float = 120.0
    bias_knot_spacing_s: float = 5.0
    holdout_every: int = 0  # cross-validation: every K-th used fix is kept out of the adjustment and compared with it (0 = off; --holdout-gnss)


@dataclass(frozen=True)
class LidarConfig:
    """Point cloud handling, plane features and correspondences."""

    time_convention: str = "auto"  # auto | relative_s | relative_ns | absolute_s | header
    time_field: str = ""  # empty = detect
    min_range: float = 1.0
    max_range: float = 80.0
    beam_divergence: float = 0.35e-3  # rad, full angle
    segment: str = "half"  # half | full head rotation per segment
    segment_static_window_s: float = 1.2  # segment length while the head does not rotate (or no encoder)
    segment_min_rate_deg_s: float = 5.0  # head rate below which the head counts as not rotating
    segment_min_fraction: float = 0.25  # a sweep tail shorter than this (of a half/full turn) joins the segment before
    segment_max_gap_s: float = 0.5  # encoder gaps longer than this close a segment (static windows fill them)
    feature_voxel: float = 1.0  # m, seed neighbourhood size
    feature_min_voxel: float = 0.25  # m, finest cell of the octree split (cells halve down to it)
    feature_min_points: int = 30
    feature_max_thickness: float = 0.02  # m, robust sigma normal to the plane
    feature_inlier_sigma: float = 2.5  # inlier band of the robust refit, in robust sigmas
    feature_min_ratio: float = 0.05  # minimum l2/l1 of a plane feature (rejects scan-line slivers)
    feature_min_extent: float = 0.3  # minimum 2-D extent sqrt(12 l2) as a fraction of the cell size
    feature_min_contrast: float = 0.8  # inliers / points within 3x the inlier band (rejects noisy volumes)
    feature_max_incidence_deg: float = 80.0  # planes seen at a larger incidence angle are rejected
    feature_min_solidity: float = 0.7  # inliers whose acquisition neighbour is an inlier too (rejects see-through fences); 0 = off
    match_max_angle_deg: float = 3.0
    match_max_distance: float = 0.15
    match_local_distance: float = 0.03  # m, distance gate between features of one segment (same trajectory error)
    match_radius: float = 0.0  # m, kd-tree search radius between feature centres; 0 = 1.5 x feature_voxel
    match_min_segments: int = 2  # object planes need features from at least this many segments
    plane_reject_sigma: float = 5.0  # correspondences with a whitened residual above this are dropped between iterations
    plane_robust_loss: str = "cauchy"
    plane_robust_threshold: float = 3.0
    # joint GNSS/IMU/LiDAR adjustment (estimation/joint.py): rounds of solve -> reject outliers
    # (-> re-associate); the last round only solves, so 1 = a single solve without rejection
    plane_outer_iterations: int = 3
    # LM iterations of the rounds before the last (their state only feeds re-association and
    # outlier rejection; the robust loss makes LM converge linearly, so full convergence there is wasted:
    # on the full car run the 4th and 5th iterations of a round changed the cost by 0.2 %, 0.1 %)
    plane_round_max_iterations: int = 3
    # variance components of the plane constraints (opt-in): after the first round, the root mean
    # square of the inliers' whitened offset and tilt residuals scale the later rounds' sigmas of each
    # component (reported as lidar.variance_factors); estimated once, as a change in a later round
    # left the final round a long linear tail (full car: step 6 455 s instead of 258 s)
    plane_variance_components: bool = False
    plane_reassociate_shift: float = 0.02  # m; re-associate when feature centres moved more (95th pct.) in a round; 0 = never
    plane_max_extent: float = 8.0  # m; object planes are cut into cubes of this size (curved terrain is planar only locally); 0 = no cut
    feature_max_points: int = 200000  # per segment: denser segments are thinned evenly for plane features (the cloud keeps all)
    trajectory_sample_hz: float = 1000.0  # dense pose grid the points are georeferenced through
    # processes for the per-segment plane features (step 5) and the final cloud (step 7); the
    # parent reads the bag meanwhile (pipeline/workers.py); 1 = everything in one process
    workers: int = 2


@dataclass(frozen=True)
class SolverConfig:
    """Batch adjustment settings."""

    knot_spacing_s: float = 0.0  # 0 = IMU period
    bias_knot_spacing_s: float = 1.0
    max_iterations: int = 20
    tolerance: float = 1.0e-6  # relative cost decrease to stop
    # absolute cost decrease (cost = chi^2 / 2) below which a step ends the iterations: 0.01 means
    # the correction still missed is ~0.14 sigma jointly over all unknowns; 0 = only `tolerance`
    min_cost_decrease: float = 0.01
    outer_iterations: int = 1  # steps 4-6 repetitions
    output_rate_hz: float = 200.0  # trajectory.tum sampling
    # weak white-noise smoothness priors on the splines (regularize the near-null modes of
    # knots at the IMU rate; far above the IMU noise at every frequency below Nyquist)
    jerk_prior_density: float = 100.0  # m/s^3/sqrt(Hz); 0 = off
    angular_acceleration_prior_density: float = 10.0  # rad/s^2/sqrt(Hz); 0 = off
    max_bias_sigma_knots: int = 12  # bias knots (evenly spread) whose marginal 1-sigma is computed
    # trajectory 1-sigma (trajectory.csv, SBET smrmsg, report): the spread of poses under this many
    # samples of the posterior (relative standard error 1/sqrt(2 k): 32 -> 12.5 %), on a grid at
    # pose_sigma_rate_hz (interpolated to the output times); 0 samples = no trajectory sigma
    pose_sigma_samples: int = 32
    pose_sigma_rate_hz: float = 2.0
    # covariances treat the slow directions (GNSS-held drifts, common shifts) exactly on a coarse
    # cubic B-spline of the trajectory at this spacing (estimation/coarse_space.py)
    covariance_coarse_spacing_s: float = 0.25
    # steps 3 and 6: a calibration component whose posterior 1-sigma exceeds this fraction of its prior
    # 1-sigma is held at the prior (not observable from the run); 0 (or >= 1) = none held
    observable_max_sigma_ratio: float = 0.7
    # ... and whose posterior multiple correlation with the GNSS datum (the trajectory's mean position)
    # is at least this (a near-gauge direction: the antenna height); 0 = every weak component is held
    observable_min_datum_correlation: float = 0.9
    variance_components: bool = True  # steps 3 and 6: Helmert variance factors of gyro, accel, GNSS per fix class, plane offsets / tilts
    variance_component_iterations: int = 10  # at most this many re-solves with updated factors
    # step 1, GNSS/INS Kalman filter + RTS smoother (estimation/kalman.py)
    kf_alignment_window_s: float = 30.0  # span over which the heading hypotheses are scored
    kf_heading_hypotheses: int = 24  # filters in the heading bank (evenly spaced); 1 = coarse heading only
    kf_gate_chi2: float = 16.27  # NIS gate of GNSS epochs (chi-square, 3 dof, 99.9 %)
    kf_max_rejections: int = 7  # consecutive down-weighted epochs (and at least 15 s) before a persistent offset of the fixes is accepted
    kf_max_interval_s: float = 0.5  # longest prediction between filter nodes (outages are split)
    kf_static_accel_std: float = 0.1  # m/s^2, RMS of the gyro-compensated accelerometer of a static start


@dataclass(frozen=True)
class LiveConfig:
    """Sliding-window smoother (kls_fusion.live.engine) and the fusion node.

    Keyframes sit at GNSS epochs (at most keyframe_rate_hz; without GNSS one every
    1/keyframe_rate_hz); lag_s is the smoother window.  reorder_buffer_s: GNSS waits until
    the IMU is that much later, older IMU samples are inserted in order.  The smoother uses
    the imu.* noise densities times noise_inflation and the bias random walks times
    bias_random_walk_factor (unmodelled scale/temperature effects; also keeps GTSAM's
    Cholesky well conditioned).  Initial alignment: a window of init_min_s..init_max_s s,
    accepted when the heading sigma is below init_max_heading_sigma_deg.  GNSS epochs with
    an innovation chi^2 (3 dof) above gnss_gate_chi2 are rejected; after gnss_reset_s s of
    rejections one is forced in.  outage_s without accepted GNSS = dead reckoning.
    estimate_imu_timing: IMU delay and gyro-z scale from the head's reversals (encoder).
    restart_keyframes: restart the smoother from its marginal every N keyframes (0 = only
    when needed); max_factor_slots: restart when its graph holds more factor slots.
    Node: odometry per IMU sample, /tf at publish_rate_hz (0 = per sample), /kls/path every
    path_decimation-th published tf pose, at most path_max_poses poses; diagnostics_rate_hz.

    Vehicle motion constraints (wheeled platforms: car, bike; off for a backpack or a
    walker, whose base sways sideways and bobs up and down):
    nhc_enabled: at every keyframe with a known encoder angle and an estimated speed above
    nhc_min_speed_mps (m/s), the velocity of the point nhc_point_base (m, base_link axes,
    from the base_link origin on the head's axis) in base_link axes has zero lateral (y) and
    vertical (z) components, with 1-sigma nhc_sigma_lateral_mps and nhc_sigma_vertical_mps
    (m/s; > 0).  That point is the one that moves along the vehicle's x axis: the rear-axle
    centre of a car, the rear wheel's contact point of a bike; elsewhere the yaw rate makes a
    lateral velocity (0.6 m ahead of the rear axle at 0.9 rad/s: 0.55 m/s).  The sigmas
    cover side slip, suspension motion (dive, bounce) and the yaw/roll-rate terms of a
    mis-measured nhc_point_base.  The velocity of the imu origin (on the rotating head,
    extrinsics.l_base_imu off the axis) is converted with the measured body rate.
    """

    lag_s: float = 5.0
    keyframe_rate_hz: float = 7.0
    reorder_buffer_s: float = 0.2
    path_decimation: int = 10
    publish_rate_hz: float = 50.0
    noise_inflation: float = 1.5
    bias_random_walk_factor: float = 2.0
    init_min_s: float = 3.0
    init_max_s: float = 30.0
    init_max_heading_sigma_deg: float = 2.0
    gnss_gate_chi2: float = 30.0
    gnss_reset_s: float = 3.0
    outage_s: float = 1.0
    estimate_imu_timing: bool = True
    restart_keyframes: int = 0
    max_factor_slots: int = 5000
    path_max_poses: int = 5000
    diagnostics_rate_hz: float = 1.0
    nhc_enabled: bool = False
    nhc_sigma_lateral_mps: float = 0.1
    nhc_sigma_vertical_mps: float = 0.1
    nhc_min_speed_mps: float = 0.5
    nhc_point_base: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    max_time_jump_s: float = 1.0  # s; IMU stamps jumping forward by more (gap or clock jump) reset the live engine


@dataclass(frozen=True)
class RecorderConfig:
    """Recorder node (kls_fusion.nodes.recorder_node).

    topics: empty = the four input topics; an entry is a topic name (type known for the
    input and live output topics) or ``name:pkg/msg/Type``.  A session folder
    output_dir/kls_<UTC time>/ holds one rosbag2 (MCAP) per split, split by size or
    duration.  flush_interval_s: the open split is flushed (chunk closed, fsync) this
    often, which bounds what a hard kill loses (``kls-fusion repair`` recovers the rest).
    Recording stops when the disk has less than min_free_space_mb free.  reliable: subscribe
    reliably (only matches reliable publishers) instead of best effort.  process_on_stop:
    start ``kls-fusion process`` on each split when the recorder stops.
    """

    output_dir: str = "recordings"
    topics: list[str] = field(default_factory=list)  # empty = the four input topics
    split_size_mb: float = 2048.0
    split_duration_s: float = 600.0
    min_free_space_mb: float = 1024.0
    process_on_stop: bool = False
    flush_interval_s: float = 1.0
    reliable: bool = False


@dataclass(frozen=True)
class InputsConfig:
    """Input checks of the bag's sensor streams (kls_fusion.io.input_checks).

    Per topic, header stamps that go back by more than max_backward_s, or jump ahead of the
    bag's log time by more than clock_jump_s, are a time fault; so is a stretch without usable
    data longer than the topic's ``*_max_gap_s`` (0 = no limit).  A fault ends ``process``
    with the topic, the time and the size of the jump.  Isolated bad samples and messages
    (non-finite values, malformed messages) are dropped and reported with their times; more
    than max_bad_fraction of a topic refuses the bag.
    """

    max_backward_s: float = 0.05  # smaller steps back are reordering: sorted and reported
    # a header stamp step that exceeds the log-time step by more than this is a jump of the sensor
    # clock; 0 = off (for bags whose log times are not receive times)
    clock_jump_s: float = 1.0
    imu_max_gap_s: float = 1.0  # longest IMU stretch without usable samples the estimators bridge
    gnss_max_gap_s: float = 300.0  # longest GNSS outage (the IMU dead-reckons through it); 0 = no limit
    encoder_max_gap_s: float = 10.0  # 0 = no limit
    points_max_gap_s: float = 10.0  # 0 = no limit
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


# fixed list lengths; every other list is free length
_LIST_LENGTHS = {
    "frame.origin_lla": (0, 3),
    "extrinsics.l_gnss": (3,),
    "extrinsics.l_scanner": (3,),
    "extrinsics.boresight_rpy_deg": (3,),
    "extrinsics.l_base_imu": (3,),
    "imu.gyro_scale_prior_ppm": (3,),
    "imu.gyro_scale_prior_sigma_ppm": (0, 3),
    "imu.gyro_bias_prior": (3,),
    "imu.gyro_bias_prior_sigma": (0, 3),
    "live.nhc_point_base": (3,),
}
_CHOICES = {
    "gnss.robust_loss": ("huber", "cauchy", "none"),
    "lidar.plane_robust_loss": ("huber", "cauchy", "none"),
    "lidar.time_convention": ("auto", "relative_s", "relative_ns", "absolute_s", "header"),
    "lidar.segment": ("half", "full"),
    "ros.odometry_child": ("base_link", "imu"),
}
_POSITIVE = {"live.nhc_sigma_lateral_mps", "live.nhc_sigma_vertical_mps", "lidar.workers",
             "gnss.correlation_time_s", "gnss.bias_knot_spacing_s", "solver.pose_sigma_rate_hz",
             "solver.covariance_coarse_spacing_s",
             # rates, intervals and limits without a documented meaning of 0
             "solver.output_rate_hz", "solver.bias_knot_spacing_s", "solver.kf_max_interval_s",
             "solver.kf_alignment_window_s", "solver.kf_gate_chi2", "solver.kf_heading_hypotheses",
             "solver.max_iterations", "solver.outer_iterations", "lidar.trajectory_sample_hz",
             "lidar.max_range", "lidar.feature_voxel", "lidar.feature_min_voxel", "lidar.feature_min_points",
             "lidar.segment_static_window_s", "lidar.plane_outer_iterations", "lidar.plane_round_max_iterations",
             "lidar.feature_max_points", "lidar.match_max_distance", "lidar.match_max_angle_deg",
             "imu.gyro_saturation", "imu.accel_saturation", "gnss.fixed_max_sigma_h", "gnss.float_max_sigma_h",
             "gnss.default_sigma_h", "gnss.default_sigma_v", "live.keyframe_rate_hz", "live.lag_s",
             "live.init_max_s", "live.max_factor_slots", "live.path_decimation", "recorder.split_size_mb",
             "recorder.split_duration_s", "ros.imu_queue_depth"}  # > 0
_UNIT_INTERVAL = {"gnss.correlated_fraction", "inputs.max_bad_fraction"}  # in [0, 1)
# sections whose defaults describe no real system: a file without them is loaded with a warning
# naming what is assumed (lever arms and mounting angles, the map origin, the IMU error model)
_ASSUMED_SECTIONS = {
    "extrinsics": ("l_gnss", "l_scanner", "boresight_rpy_deg"),
    "frame": ("origin_lla", "output_crs"),
    "imu": ("gyro_noise_density", "accel_noise_density", "gyro_bias_instability", "accel_bias_instability"),
}
_NON_NEGATIVE = {"live.nhc_min_speed_mps", "solver.pose_sigma_samples"}  # >= 0, beside the suffixes below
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


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.') or ROOT_KEY}': expected a mapping, got {data!r}")
    for name in [n for n in data if prefix + str(n) in RETIRED_KEYS]:
        warnings.warn(f"config key '{prefix}{name}' is not used and was ignored: {RETIRED_KEYS[prefix + name]}",
                      stacklevel=2)
        data = {k: v for k, v in data.items() if k != name}
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown config key '{prefix}{unknown[0]}' (known in this section: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = prefix + f.name
        ann = hints[f.name]
        if isinstance(ann, type) and dataclasses.is_dataclass(ann):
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
    values = ", ".join(f"{k} {getattr(section, k)!r}" for k in _ASSUMED_SECTIONS[name])
    if name == "frame":
        values += " (the map origin is the first RTK-fixed fix, clouds in map ENU)"
    return values


def missing_section_warnings(data: Any) -> list[str]:
    """Warnings for the sections of :data:`_ASSUMED_SECTIONS` that ``data`` (the parameter dict) lacks."""
    data = data if isinstance(data, dict) else {}
    defaults = Config()
    return [f"config has no {name} section: assuming {_assumed(name, getattr(defaults, name))}"
            for name in _ASSUMED_SECTIONS if name not in data]


def check_config(cfg: Config) -> None:
    """Checks across keys (ConfigError naming the keys): range limits, time windows, thresholds, CRS."""
    lat = cfg.frame.origin_lla
    if lat and not (-90.0 <= lat[0] <= 90.0 and -180.0 <= lat[1] <= 180.0):
        raise ConfigError(f"config key 'frame.origin_lla': latitude/longitude out of range: {lat!r}")
    pairs = (
        ("lidar.min_range", cfg.lidar.min_range, "lidar.max_range", cfg.lidar.max_range),
        ("lidar.feature_min_voxel", cfg.lidar.feature_min_voxel, "lidar.feature_voxel", cfg.lidar.feature_voxel),
        ("live.init_min_s", cfg.live.init_min_s, "live.init_max_s", cfg.live.init_max_s),
        ("gnss.fixed_max_sigma_h", cfg.gnss.fixed_max_sigma_h, "gnss.float_max_sigma_h", cfg.gnss.float_max_sigma_h),
    )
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
    """Config from the parsed YAML (with or without the ``kls_fusion/ros__parameters`` wrapper)."""
    from kls_fusion.io.ros_params import node_parameters

    if isinstance(data, dict) and ROOT_KEY in data:
        node = data[ROOT_KEY]
        if not isinstance(node, dict) or PARAMS_KEY not in node:
            raise ConfigError(f"config key '{ROOT_KEY}': expected '{PARAMS_KEY}' under it")
    data, _ros_reserved = node_parameters(data)  # '/**', '/ns/node' keys, dotted names; use_sim_time apart
    cfg: Config = _build(Config, data, "")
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
    """A copy of ``cfg`` with fields of sections replaced: replace(cfg, imu={"delay_s": 0.003})."""
    out = cfg
    for name, values in sections.items():
        section = getattr(out, name)
        merged = dataclasses.asdict(section) | values
        out = dataclasses.replace(out, **{name: _build(type(section), merged, name + ".")})
    check_config(out)
    return out
