"""A compact, exactly consistent synthetic run for the live engine's tests and benchmark.

Not the project simulator (:mod:`kls_fusion.sim`, which also ray-casts a scene): this
module makes only the navigation sensors of a car carrying the rotating scanner head,
fast enough for unit tests (30 s in well under a second) and with exact truth.

Kinematics (MATH.md conventions): the base (``base_link``) drives a smooth wiggly road
(position = straight line + sinusoids, analytic in t), yaw along the velocity, small
roll/pitch oscillations (optionally on top of the road's slope, ``pitch_follows_road``); the head turns about the base z axis at +-``head_rate_deg_s``
with raised-cosine reversal ramps; ``R_map_imu(t) = R_map_base(t) Rz(theta(t))`` and
``p_map_imu = p_base + R_map_base (l_base_axis + Rz(theta) r_axis_imu)``.  The IMU is
computed from the pose function by 5-point finite differences (h = 1 ms, errors
< 1e-7 m/s^2 and < 1e-9 rad/s) through :mod:`kls_fusion.geometry.earth`:
``f = R^T (a + 2 w_ie x v - g(p))``, ``omega = omega_body + R^T w_ie``.

Sensor errors: white noise (density * sqrt(rate) per sample), turn-on bias + bias random
walk, per-axis scale factors, and an IMU delay (stamp = physical time + delay).  GNSS:
antenna at ``l_gnss`` (imu axes), white noise plus a first-order Gauss-Markov part,
covariance in the fix, status 2, optional outages.  Encoder: theta wrapped to [-pi, pi).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kls_fusion.config import Config, config_from_dict
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import ideal_imu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.types import FrameAngles, GnssFixes, ImuSamples, PoseSamples

NS = 1_000_000_000


@dataclass(frozen=True)
class SyntheticSettings:
    """What to synthesize.  Angles in degrees where the name says so, SI otherwise."""

    duration_s: float = 30.0
    start_ns: int = 1_700_000_000 * NS
    seed: int = 1
    imu_rate_hz: float = 400.0
    gnss_rate_hz: float = 7.0
    encoder_rate_hz: float = 100.0
    # platform motion
    speed: float = 8.0  # mean speed m/s
    initial_yaw_deg: float = 30.0  # direction of travel at t = 0 (ENU, from east)
    wiggle_amplitude: float = 25.0  # m, lateral sinusoid amplitudes
    roll_pitch_amplitude_deg: float = 1.5
    # the body pitches with the road's slope (a wheeled vehicle: the base's velocity in its own
    # axes has no vertical part but the oscillations); False: pitch is the oscillation alone,
    # and the road's climb rate (up to 0.045 m/s) is a vertical velocity in base axes
    pitch_follows_road: bool = False
    rotate_head: bool = True
    head_rate_deg_s: float = 150.0
    reversal_period_s: float = 15.0
    ramp_s: float = 0.75
    head_phase_deg: float = 0.0  # theta at t = 0
    # mounting (truth)
    l_gnss: tuple[float, float, float] = (0.15, 0.05, 0.30)
    r_axis_imu: tuple[float, float, float] = (0.04, -0.01, 0.0)
    l_base_axis: tuple[float, float, float] = (0.0, 0.0, 0.20)
    # IMU errors (truth); densities as in ImuConfig
    gyro_noise_density: float = 5.8e-5  # 0.2 deg/sqrt(h)
    accel_noise_density: float = 8.3e-4  # 0.05 m/s/sqrt(h)
    gyro_bias_random_walk: float = 2.0e-6
    accel_bias_random_walk: float = 2.0e-5
    gyro_turn_on_bias: float = 1.0e-3  # 1-sigma per axis, rad/s
    accel_turn_on_bias: float = 2.0e-2  # m/s^2
    gyro_scale_ppm: tuple[float, float, float] = (400.0, -300.0, 600.0)
    accel_scale_ppm: tuple[float, float, float] = (300.0, 500.0, -400.0)
    imu_delay_s: float = 0.003
    gyro_scale_sigma_ppm: float = 1000.0  # the config's prior (imu.gyro.scale_sigma_ppm)
    noise: bool = True
    # GNSS
    gnss_sigma_h: float = 0.012
    gnss_sigma_v: float = 0.025
    gnss_gm_fraction: float = 0.3  # share of the variance in a Gauss-Markov process
    gnss_gm_tau_s: float = 120.0
    outages: tuple[tuple[float, float], ...] = ()  # (start s, length s)
    origin_lla: tuple[float, float, float] = (48.1, 11.6, 520.0)


# An automotive-grade MEMS IMU (the class's datasheet figures: gyro 0.014 deg/s/sqrt(Hz), turn-on
# bias up to +-1 deg/s, scale +-1 %; accelerometer 175 ug/sqrt(Hz), offset +-20 mg), as
# SyntheticSettings fields: the truth drawn with these sigmas and a config stating them.
AUTOMOTIVE_IMU: dict[str, Any] = {
    "gyro_noise_density": 2.4e-4,
    "accel_noise_density": 1.7e-3,
    "gyro_bias_random_walk": 1.0e-5,
    "accel_bias_random_walk": 1.0e-4,
    "gyro_turn_on_bias": 8.7e-3,  # 0.5 deg/s
    "accel_turn_on_bias": 0.1,
    "gyro_scale_ppm": (3000.0, -2000.0, 4000.0),
    "accel_scale_ppm": (2000.0, 3000.0, -2000.0),
    "gyro_scale_sigma_ppm": 5000.0,
}


@dataclass(frozen=True, eq=False)
class SyntheticRun:
    """The sensor streams, the truth and a matching nominal config."""

    settings: SyntheticSettings
    imu: ImuSamples
    gnss: GnssFixes
    frame_angles: FrameAngles
    truth: PoseSamples  # imu pose in map at the IMU's physical sample times
    truth_velocity: np.ndarray  # (n, 3) m/s, map
    config: Config = field(repr=False, default_factory=Config)

    def truth_at(self, t_ns: np.ndarray) -> PoseSamples:
        """Exact truth pose of imu in map at times ``t_ns`` (physical, int64 ns)."""
        t = (np.asarray(t_ns, dtype=np.int64) - self.settings.start_ns) / NS
        p, R = _imu_pose(self.settings, t)
        return PoseSamples(t_ns=np.asarray(t_ns, dtype=np.int64), p=p, q=so3.matrix_to_quat(R))


# ------------------------------------------------------------------ kinematics


def _sinusoids(s: SyntheticSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(amplitude (k,), angular frequency (k,), phase (k,)) for x, y, z lateral wiggles."""
    a = s.wiggle_amplitude
    amp = np.array([[0.4 * a, 0.15 * a], [a, 0.3 * a], [0.4, 0.15]])
    w = np.array([[0.11, 0.31], [0.07, 0.23], [0.05, 0.17]])
    ph = np.array([[0.3, 1.1], [0.0, 2.0], [0.5, 1.5]])
    return amp, w, ph


def _base_position(s: SyntheticSettings, t: np.ndarray) -> np.ndarray:
    """(n, 3) base_link origin in map: along-track line + sinusoids (in a rotated frame)."""
    amp, w, ph = _sinusoids(s)
    along = s.speed * t
    local = np.zeros(t.shape + (3,))
    local[..., 0] = along
    for axis in range(3):
        for k in range(amp.shape[1]):
            local[..., axis] += amp[axis, k] * (np.sin(w[axis, k] * t + ph[axis, k]) - np.sin(ph[axis, k]))
    return _rotate_yaw(local, s.initial_yaw_deg)


def _rotate_yaw(local: np.ndarray, yaw_deg: float) -> np.ndarray:
    """Vectors (..., 3) rotated about z by yaw_deg (the run's initial heading)."""
    yaw0 = np.radians(yaw_deg)
    c, sn = np.cos(yaw0), np.sin(yaw0)
    out = np.empty_like(local)
    out[..., 0] = c * local[..., 0] - sn * local[..., 1]
    out[..., 1] = sn * local[..., 0] + c * local[..., 1]
    out[..., 2] = local[..., 2]
    return out


def _base_velocity(s: SyntheticSettings, t: np.ndarray) -> np.ndarray:
    amp, w, ph = _sinusoids(s)
    local = np.zeros(t.shape + (3,))
    local[..., 0] = s.speed
    for axis in range(3):
        for k in range(amp.shape[1]):
            local[..., axis] += amp[axis, k] * w[axis, k] * np.cos(w[axis, k] * t + ph[axis, k])
    return _rotate_yaw(local, s.initial_yaw_deg)


def head_angle(s: SyntheticSettings, t: np.ndarray) -> np.ndarray:
    """Unwrapped head angle theta(t) (rad): +-rate plateaus joined by raised-cosine rate ramps.

    Reversal k (k >= 1) is centred at ``k * reversal_period_s``; during a ramp of length T
    starting at a = c - T/2 the rate is sign * w * cos(pi (t - a) / T), whose integral over
    the ramp is zero, so theta at a ramp's end equals theta at its start.
    """
    t = np.asarray(t, dtype=float)
    th0 = np.radians(s.head_phase_deg)
    if not s.rotate_head:
        return np.full(t.shape, th0)
    w = np.radians(s.head_rate_deg_s)
    P, T = s.reversal_period_s, s.ramp_s
    k = np.floor((t + 0.5 * T) / P).astype(np.int64)  # reversals started so far
    k = np.maximum(k, 0)
    # theta at the end of ramp j (= start of ramp j): sum of plateaus before it
    # plateau 0: [0, P - T/2] with sign +1; plateau j (j >= 1): [jP + T/2, (j+1)P - T/2], sign (-1)^j
    # theta(start of ramp k) = w * [ (P - T/2) + sum_{j=1}^{k-1} (-1)^j (P - T) ]
    j = np.arange(1, int(k.max(initial=0)) + 2)
    alt = np.concatenate([[0.0], np.cumsum((-1.0) ** j * (P - T))])  # alt[m] = sum_{j=1}^{m}
    km1 = np.maximum(k - 1, 0)
    theta_ramp_start = w * ((P - 0.5 * T) + alt[km1])
    sign_before = (-1.0) ** (k - 1)  # rate sign on the plateau before ramp k
    a = k * P - 0.5 * T
    in_ramp = (t >= a) & (t < a + T) & (k >= 1)
    out = np.where(
        k == 0,
        w * np.minimum(t, P - 0.5 * T),
        theta_ramp_start,
    )
    # inside ramp k: theta = start + sign * w * T/pi * sin(pi (t - a)/T)
    ramp_part = sign_before * w * T / np.pi * np.sin(np.pi * (t - a) / T)
    # after ramp k, on plateau k: theta = start + (-1)^k w (t - a - T)
    plateau_part = (-1.0) ** k * w * (t - a - T)
    out = np.where((k >= 1) & in_ramp, out + ramp_part, out)
    out = np.where((k >= 1) & ~in_ramp, out + plateau_part, out)
    return th0 + out


def _base_rotation(s: SyntheticSettings, t: np.ndarray) -> np.ndarray:
    v = _base_velocity(s, t)
    yaw = np.arctan2(v[..., 1], v[..., 0])
    amp = np.radians(s.roll_pitch_amplitude_deg)
    roll = amp * (0.6 * np.sin(2.1 * t + 0.3) + 0.4 * np.sin(5.3 * t))
    pitch = amp * (0.5 * np.sin(1.3 * t + 1.0) + 0.3 * np.sin(7.1 * t + 0.2))
    if s.pitch_follows_road:  # nose up on a climb: Ry(pitch) turns x towards -z for pitch > 0
        pitch = pitch - np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    return so3.euler_zyx_to_matrix(roll, pitch, yaw)


def _rz(theta: np.ndarray) -> np.ndarray:
    c, sn = np.cos(theta), np.sin(theta)
    R = np.zeros(np.shape(theta) + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -sn
    R[..., 1, 0] = sn
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R


def _imu_pose(s: SyntheticSettings, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_map_imu (n, 3), R_map_imu (n, 3, 3)) at seconds t since the start."""
    t = np.asarray(t, dtype=float)
    R_map_base = _base_rotation(s, t)
    Rz = _rz(head_angle(s, t))
    arm = np.asarray(s.l_base_axis) + Rz @ np.asarray(s.r_axis_imu)
    p = _base_position(s, t) + np.einsum("nij,nj->ni", R_map_base, arm)
    return p, R_map_base @ Rz


def _derivatives(s: SyntheticSettings, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """p, v, a (n, 3) and R (n, 3, 3), omega_body (n, 3) by 5-point central differences."""
    h = 1e-3
    offs = np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) * h
    tt = t[:, None] + offs[None, :]
    p, R = _imu_pose(s, tt.reshape(-1))
    p = p.reshape(t.size, 5, 3)
    R = R.reshape(t.size, 5, 3, 3)
    c1 = np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / (12.0 * h)
    c2 = np.array([-1.0, 16.0, -30.0, 16.0, -1.0]) / (12.0 * h * h)
    v = np.einsum("k,nkj->nj", c1, p)
    a = np.einsum("k,nkj->nj", c2, p)
    Rdot = np.einsum("k,nkij->nij", c1, R)
    R0 = R[:, 2]
    omega_body = so3.vee(np.einsum("nji,njk->nik", R0, Rdot))
    return p[:, 2], v, a, R0, omega_body


# ------------------------------------------------------------------ sensors


def synthesize(settings: SyntheticSettings | None = None) -> SyntheticRun:
    """Make a run: IMU (400 Hz), GNSS (7 Hz), encoder (100 Hz) and the truth."""
    s = settings or SyntheticSettings()
    rng = np.random.default_rng(s.seed)
    origin = np.asarray(s.origin_lla, dtype=float)
    frame = LocalFrame(origin)

    # IMU at physical times k / rate (stamps = physical + delay)
    n_imu = int(np.floor(s.duration_s * s.imu_rate_hz)) + 1
    t_imu = np.arange(n_imu) / s.imu_rate_hz
    p, v, a, R, omega_body = _derivatives(s, t_imu)
    w_true, f_true = ideal_imu(R, p, v, a, omega_body, origin)
    dt = 1.0 / s.imu_rate_hz
    if s.noise:
        bg = rng.normal(0.0, s.gyro_turn_on_bias, 3) + np.cumsum(
            rng.normal(0.0, s.gyro_bias_random_walk * np.sqrt(dt), (n_imu, 3)), axis=0
        )
        ba = rng.normal(0.0, s.accel_turn_on_bias, 3) + np.cumsum(
            rng.normal(0.0, s.accel_bias_random_walk * np.sqrt(dt), (n_imu, 3)), axis=0
        )
        ng = rng.normal(0.0, s.gyro_noise_density * np.sqrt(s.imu_rate_hz), (n_imu, 3))
        na = rng.normal(0.0, s.accel_noise_density * np.sqrt(s.imu_rate_hz), (n_imu, 3))
        sg = 1.0 + np.asarray(s.gyro_scale_ppm) * 1e-6
        sa = 1.0 + np.asarray(s.accel_scale_ppm) * 1e-6
        delay = s.imu_delay_s
    else:
        bg = ba = ng = na = np.zeros((n_imu, 3))
        sg = sa = np.ones(3)
        delay = 0.0
    gyro = sg * w_true + bg + ng
    accel = sa * f_true + ba + na
    t_phys_ns = s.start_ns + np.round(t_imu * NS).astype(np.int64)
    imu = ImuSamples(t_ns=t_phys_ns + int(round(delay * NS)), gyro=gyro, accel=accel)
    truth = PoseSamples(t_ns=t_phys_ns, p=p, q=so3.matrix_to_quat(R))

    # GNSS
    n_g = int(np.floor(s.duration_s * s.gnss_rate_hz)) + 1
    t_g = np.arange(n_g) / s.gnss_rate_hz
    keep = np.ones(n_g, dtype=bool)
    for start, length in s.outages:
        keep &= ~((t_g >= start) & (t_g < start + length))
    pg, Rg = _imu_pose(s, t_g)
    antenna = pg + np.einsum("nij,j->ni", Rg, np.asarray(s.l_gnss))
    sig = np.array([s.gnss_sigma_h, s.gnss_sigma_h, s.gnss_sigma_v])
    if s.noise:
        white = rng.normal(0.0, 1.0, (n_g, 3)) * sig * np.sqrt(1.0 - s.gnss_gm_fraction)
        phi = np.exp(-1.0 / (s.gnss_rate_hz * s.gnss_gm_tau_s))
        drive = rng.normal(0.0, 1.0, (n_g, 3)) * sig * np.sqrt(s.gnss_gm_fraction * (1.0 - phi * phi))
        gm = np.zeros((n_g, 3))
        gm[0] = rng.normal(0.0, 1.0, 3) * sig * np.sqrt(s.gnss_gm_fraction)
        for i in range(1, n_g):  # a short AR(1) recursion (7 per second)
            gm[i] = phi * gm[i - 1] + drive[i]
        antenna = antenna + white + gm
    lla = frame.enu_to_lla(antenna)
    cov = np.zeros((n_g, 3, 3))
    cov[:, [0, 1, 2], [0, 1, 2]] = sig**2
    gnss = GnssFixes(
        t_ns=s.start_ns + np.round(t_g * NS).astype(np.int64),
        lla=lla,
        cov=cov,
        status=np.full(n_g, 2, dtype=np.int8),
        cov_type=np.full(n_g, 2, dtype=np.int8),
    ).select(keep)

    # encoder
    n_e = int(np.floor(s.duration_s * s.encoder_rate_hz)) + 1
    t_e = np.arange(n_e) / s.encoder_rate_hz
    theta = head_angle(s, t_e)
    wrapped = (theta + np.pi) % (2.0 * np.pi) - np.pi
    enc = FrameAngles(t_ns=s.start_ns + np.round(t_e * NS).astype(np.int64), angle=wrapped)

    cfg = config_from_dict(
        {
            "frame": {"origin_lla": list(map(float, origin))},
            "extrinsics": {"l_gnss": list(map(float, s.l_gnss))},
            "imu": {
                "gyro.noise_density": float(s.gyro_noise_density),
                "accel.noise_density": float(s.accel_noise_density),
                "gyro.bias_random_walk": float(s.gyro_bias_random_walk),
                "accel.bias_random_walk": float(s.accel_bias_random_walk),
                "gyro.turn_on_bias_sigma": float(max(s.gyro_turn_on_bias, 1e-4)),
                "accel.turn_on_bias_sigma": float(max(s.accel_turn_on_bias, 1e-3)),
                "delay_s": 0.0,
                "gyro.scale_sigma_ppm": float(s.gyro_scale_sigma_ppm),
            },
        }
    )
    return SyntheticRun(settings=s, imu=imu, gnss=gnss, frame_angles=enc, truth=truth, truth_velocity=v, config=cfg)


def write_bag(run: SyntheticRun, path: str, *, gnss_latency_s: float = 0.05, points_hz: float = 0.0,
              points_per_message: int = 2000) -> dict[str, int]:
    """Write the run as a rosbag2 (MCAP) with the four input topics of DESIGN.md.

    Log time = stamp (GNSS: + ``gnss_latency_s``).  With ``points_hz`` > 0, PointCloud2
    messages of ``points_per_message`` random points (not a scene: a payload for transport
    and recorder tests).  Returns messages per topic.
    """
    from kls_fusion.io.bags import BagWriter
    from kls_fusion.types import Scan
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.joint_state import frame_angles_to_msgs
    from msg_adapters.navsatfix import gnss_to_msgs
    from msg_adapters.pointcloud2 import scan_to_msg

    topics = {
        "/imu/data": "sensor_msgs/msg/Imu",
        "/gnss/fix": "sensor_msgs/msg/NavSatFix",
        "/scanner/frame_angle": "sensor_msgs/msg/JointState",
    }
    if points_hz > 0:
        topics["/scanner/points"] = "sensor_msgs/msg/PointCloud2"
    events: list[tuple[int, str, Any]] = []
    for t, m in zip(run.imu.t_ns.tolist(), imu_to_msgs(run.imu)):
        events.append((t, "/imu/data", m))
    lat = int(gnss_latency_s * NS)
    for t, m in zip(run.gnss.t_ns.tolist(), gnss_to_msgs(run.gnss)):
        events.append((t + lat, "/gnss/fix", m))
    for t, m in zip(run.frame_angles.t_ns.tolist(), frame_angles_to_msgs(run.frame_angles)):
        events.append((t, "/scanner/frame_angle", m))
    if points_hz > 0:
        rng = np.random.default_rng(run.settings.seed)
        t0, t1 = int(run.imu.t_ns[0]), int(run.imu.t_ns[-1])
        for stamp in range(t0, t1, int(NS / points_hz)):
            n = points_per_message
            scan = Scan(t_ns=stamp + np.arange(n, dtype=np.int64) * 1000, xyz=rng.normal(0.0, 10.0, (n, 3)),
                        intensity=rng.random(n).astype(np.float32), stamp_ns=stamp)
            events.append((stamp, "/scanner/points", scan_to_msg(scan)))
    events.sort(key=lambda e: e[0])
    counts = {t: 0 for t in topics}
    with BagWriter(path) as writer:
        for topic, msgtype in topics.items():
            writer.add_topic(topic, msgtype)
        for t, topic, msg in events:
            writer.write(topic, t, msg)
            counts[topic] += 1
    return counts
