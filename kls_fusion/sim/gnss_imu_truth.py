"""Analytic truth for GNSS/IMU tests and the bench: smooth vehicle motion + rotating head.

R_map_imu(t) = Rz(yaw) Ry(pitch) Rx(roll) Rz(head), every angle an analytic function, so the
body angular velocity is exact: omega = sum_i (R_{i+1} ... R_4)^T e_i angle_i'.  Position is
analytic with exact v and a.  IMU readings follow MATH.md's model (normal gravity at the
point, Earth rate, Coriolis) with scale factors, biases, a delay and white noise; GNSS
antenna fixes p + R l_g plus noise (:func:`kls_fusion.geometry.earth.ideal_imu` for the
error-free readings).  Used by the GNSS/IMU and joint-adjustment tests and their benches.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import ideal_imu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.types import ImuSamples, PoseSamples

ORIGIN = np.array([48.1, 11.6, 520.0])
EX, EY, EZ = np.eye(3)


def _rot(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    return so3.exp(ang[:, None] * axis[None, :])


@dataclass
class Truth:
    """The analytic trajectory: call with float seconds."""

    speed: float = 8.0  # m/s along x (car)
    head_rate: float = np.radians(150.0)  # peak head rate
    head_period: float = 15.0  # s between reversals

    # angles and their rates (rad, rad/s)
    def _angles(self, t: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        yaw = 0.3 + 0.2 * np.sin(0.2 * t)
        yawd = 0.04 * np.cos(0.2 * t)
        pitch = 0.02 * np.sin(0.7 * t + 0.3)
        pitchd = 0.014 * np.cos(0.7 * t + 0.3)
        roll = 0.03 * np.sin(1.1 * t)
        rolld = 0.033 * np.cos(1.1 * t)
        A = self.head_rate * self.head_period / np.pi
        head = A * (1.0 - np.cos(np.pi * t / self.head_period))
        headd = self.head_rate * np.sin(np.pi * t / self.head_period)
        return [(EZ, yaw, yawd), (EY, pitch, pitchd), (EX, roll, rolld), (EZ, head, headd)]

    def rotation(self, t: np.ndarray) -> np.ndarray:
        R = np.broadcast_to(np.eye(3), (t.shape[0], 3, 3)).copy()
        for axis, ang, _ in self._angles(t):
            R = R @ _rot(axis, ang)
        return R

    def omega_body(self, t: np.ndarray) -> np.ndarray:
        parts = self._angles(t)
        Rs = [_rot(axis, ang) for axis, ang, _ in parts]
        w = np.zeros((t.shape[0], 3))
        suffix = np.broadcast_to(np.eye(3), (t.shape[0], 3, 3)).copy()
        for i in range(len(parts) - 1, -1, -1):
            axis, _, rate = parts[i]
            w += np.einsum("nji,j->ni", suffix, axis) * rate[:, None]
            suffix = Rs[i] @ suffix
        return w

    def position(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        c = [(self.speed, 0.0, 0.0), (4.0, 0.35, 0.0), (8.0, 0.3, 1.0), (0.3, 0.5, 0.2)]
        out = np.zeros((t.shape[0], 3))
        if derivative == 0:
            out[:, 0] = self.speed * t
        elif derivative == 1:
            out[:, 0] = self.speed
        # x: + 4 sin(0.35 t); y: 8 sin(0.3 t + 1); z: 0.3 sin(0.5 t + 0.2)
        for axis, (amp, w, ph) in zip((0, 1, 2), c[1:]):
            k = derivative % 4
            f = [np.sin, np.cos, lambda x: -np.sin(x), lambda x: -np.cos(x)][k]
            out[:, axis] += amp * w**derivative * f(w * t + ph)
        return out


@dataclass
class Dataset:
    imu: ImuSamples
    epochs: GnssEpochs
    frame: LocalFrame
    truth: Truth
    t0_ns: int
    gyro_scale: np.ndarray
    accel_scale: np.ndarray
    bias_t: np.ndarray  # (n,) physical times (s) of the bias samples
    gyro_bias: np.ndarray  # (n, 3) true gyro bias, a random walk (rad/s)
    accel_bias: np.ndarray  # (n, 3) true accelerometer bias (m/s^2)
    delay_s: float
    l_gnss: np.ndarray

    def seconds(self, t_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(t_ns, np.int64) - self.t0_ns) * 1e-9

    def bias_at(self, which: str, t_s: np.ndarray) -> np.ndarray:
        """True bias (k, 3) at physical times t_s (s after t0)."""
        b = self.gyro_bias if which == "gyro" else self.accel_bias
        return np.column_stack([np.interp(t_s, self.bias_t, b[:, k]) for k in range(3)])

    def true_poses(self, t_ns: np.ndarray) -> PoseSamples:
        t = self.seconds(t_ns)
        return PoseSamples(np.asarray(t_ns, np.int64), self.truth.position(t), so3.matrix_to_quat(self.truth.rotation(t)))


def make_dataset(
    duration: float = 12.0,
    imu_rate: float = 400.0,
    gnss_rate: float = 7.0,
    *,
    seed: int = 0,
    gyro_noise_density: float = 1e-4,
    accel_noise_density: float = 1e-3,
    gnss_sigma: tuple[float, float, float] = (0.01, 0.01, 0.02),
    delay_s: float = 0.002,
    noise: bool = True,
    t0_ns: int = 1_700_000_000_000_000_000,
) -> Dataset:
    """A synthetic recording with known truth; IMU stamps = physical time + delay."""
    rng = np.random.default_rng(seed)
    truth = Truth()
    frame = LocalFrame(ORIGIN)
    n = int(round(duration * imu_rate)) + 1
    stamps = np.arange(n) / imu_rate
    t = stamps - delay_s
    R = truth.rotation(t)
    p, v, a = truth.position(t), truth.position(t, 1), truth.position(t, 2)
    omega, f = ideal_imu(R, p, v, a, truth.omega_body(t), ORIGIN)
    gs = np.array([300.0, -200.0, 450.0]) * 1e-6
    as_ = np.array([-150.0, 250.0, 100.0]) * 1e-6
    # biases: turn-on value + random walk with the densities of the default config
    dtb = 1.0 / imu_rate
    gb = np.array([2e-4, -3e-4, 1e-4]) + np.cumsum(rng.normal(scale=2e-6 * np.sqrt(dtb), size=(n, 3)), axis=0)
    ab = np.array([0.02, -0.015, 0.03]) + np.cumsum(rng.normal(scale=2e-5 * np.sqrt(dtb), size=(n, 3)), axis=0)
    gyro = (1 + gs) * omega + gb
    accel = (1 + as_) * f + ab
    if noise:
        gyro = gyro + rng.normal(scale=gyro_noise_density * np.sqrt(imu_rate), size=gyro.shape)
        accel = accel + rng.normal(scale=accel_noise_density * np.sqrt(imu_rate), size=accel.shape)
    t_imu_ns = t0_ns + np.round(stamps * 1e9).astype(np.int64)
    imu = ImuSamples(t_imu_ns, gyro, accel)

    l_g = np.array([0.25, 0.10, 0.45])
    tg = np.arange(0.05, duration - 0.05, 1.0 / gnss_rate)
    Rg = truth.rotation(tg)
    enu = truth.position(tg) + Rg @ l_g
    sig = np.array(gnss_sigma)
    if noise:
        enu = enu + rng.normal(size=enu.shape) * sig
    m = tg.shape[0]
    cov = np.broadcast_to(np.diag(sig**2), (m, 3, 3)).copy()
    epochs = GnssEpochs(t0_ns + np.round(tg * 1e9).astype(np.int64), enu, cov, np.zeros(m, np.int8),
                        np.ones(m), np.ones(m, bool))
    return Dataset(imu, epochs, frame, truth, t0_ns, gs, as_, t, gb, ab, delay_s, l_g)


@dataclass
class Init:
    """An initial trajectory (like a KalmanResult): poses, velocity, biases."""

    poses: PoseSamples
    velocity: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray


def perturbed_init(ds: Dataset, *, pos_err: float = 0.05, rot_err_deg: float = 0.3, seed: int = 1,
                   rate: float | None = None) -> Init:
    """Truth at the IMU stamps (or at ``rate``) with smooth position/rotation errors."""
    rng = np.random.default_rng(seed)
    if rate is None:
        t_ns = ds.imu.t_ns
    else:
        t_ns = ds.imu.t_ns[0] + np.arange(0, ds.imu.t_ns[-1] - ds.imu.t_ns[0], int(1e9 / rate))
    t = ds.seconds(t_ns)
    ph = rng.uniform(0, 2 * np.pi, 6)
    dp = pos_err * np.stack([np.sin(0.5 * t + ph[k]) for k in range(3)], axis=1)
    dr = np.radians(rot_err_deg) * np.stack([np.sin(0.3 * t + ph[3 + k]) for k in range(3)], axis=1)
    p = ds.truth.position(t) + dp
    R = ds.truth.rotation(t) @ so3.exp(dr)
    v = ds.truth.position(t, 1) + 0.02 * rng.normal(size=(t.shape[0], 3))
    return Init(PoseSamples(t_ns, p, so3.matrix_to_quat(R)), v, np.zeros(3), np.zeros(3))
