"""Small analytic GNSS/IMU generator for the Kalman, alignment and strapdown tests and the Kalman bench.

Truth: a car-like path (analytic in a "vehicle time" u(t) that starts with an optional
standstill and a C2 quintic speed ramp), vehicle yaw along the path, small analytic
pitch/roll; a head turning about the base z axis at +-150 deg/s with reversals every 15 s
(Lanczos-smoothed Fourier square wave of the rate, integrated analytically).  The IMU sits on
the rotation axis: R_map_imu = R_map_base Rz(alpha), p_imu = p_base.  Exact IMU readings from
kls_fusion.geometry.earth (gravity, Earth rate, Coriolis), then scale, bias (random walk) and
white noise; GNSS antenna at a lever arm at 7 Hz with 2 cm (3 cm vertical) noise.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kls_fusion.config import Config, replace
from kls_fusion.estimation.inertial.preprocess import QUALITY_FIXED, GnssEpochs
from kls_fusion.geometry import so3
from kls_fusion.geometry.earth import ideal_imu
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.types import FrameAngles, ImuSamples

T0_NS = 1_700_000_000 * 10**9
ORIGIN = (48.2082, 16.3738, 180.0)
HEAD_RATE = np.radians(150.0)
REVERSAL_S = 15.0


@dataclass
class SynthSettings:
    duration: float = 60.0
    rate: float = 400.0
    gnss_rate: float = 7.0
    seed: int = 0
    yaw0: float = 0.3  # rad, rotation of the whole path (vehicle heading at the start)
    head0: float = 0.0  # rad, head angle at t = 0
    head_phase: float = 4.0  # s, shift of the reversal schedule
    rotate: bool = True
    static_s: float = 0.0  # standstill at the start
    ramp_s: float = 4.0  # speed ramp after the standstill (0: moving at full speed from t = 0)
    speed: float = 8.0  # m/s
    lever: tuple[float, float, float] = (0.15, -0.05, 0.35)  # l_imu_gnss truth
    gnss_sigma_h: float = 0.02
    gnss_sigma_v: float = 0.03
    noise: bool = True
    gyro_density: float = 1.0e-4
    accel_density: float = 1.0e-3
    gyro_bias: tuple[float, float, float] | None = None  # None: random N(0, 1e-3)
    accel_bias: tuple[float, float, float] | None = None  # None: random N(0, 2e-2)
    gyro_rw: float = 2.0e-6
    accel_rw: float = 2.0e-5
    scale_ppm: float = 300.0
    outages: list[tuple[float, float]] = field(default_factory=list)  # (start s, length s)
    delay: float = 0.0  # s, IMU stamp minus physical time
    frame_rate: float = 100.0


# ------------------------------------------------------------------ analytic truth


def _vehicle_time(t: np.ndarray, s: SynthSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """u(t), r = du/dt, r' = d2u/dt2 (standstill, quintic smoothstep ramp, then u = t + const)."""
    if s.ramp_s <= 0.0:
        return t - s.static_s, np.ones_like(t), np.zeros_like(t)
    x = np.clip((t - s.static_s) / s.ramp_s, 0.0, 1.0)
    r = x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
    rp = np.where((x > 0) & (x < 1), 30.0 * x * x * (1.0 - x) ** 2 / s.ramp_s, 0.0)
    u_ramp = s.ramp_s * x**4 * (2.5 - 3.0 * x + x * x)
    u = np.where(t - s.static_s > s.ramp_s, 0.5 * s.ramp_s + (t - s.static_s - s.ramp_s), u_ramp)
    return u, r, rp


_PATH = dict(B=4.0, w1=0.3, C=60.0, w2=0.08, D=6.0, w3=0.25, Az=1.5, wz=0.1)


def _path(u: np.ndarray, V: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planar-ish path X(u) and its u-derivatives, each (n, 3), before the yaw0 rotation."""
    c = _PATH
    x = V * u + c["B"] * np.sin(c["w1"] * u)
    xu = V + c["B"] * c["w1"] * np.cos(c["w1"] * u)
    xuu = -c["B"] * c["w1"] ** 2 * np.sin(c["w1"] * u)
    y = c["C"] * (1 - np.cos(c["w2"] * u)) + c["D"] * np.sin(c["w3"] * u)
    yu = c["C"] * c["w2"] * np.sin(c["w2"] * u) + c["D"] * c["w3"] * np.cos(c["w3"] * u)
    yuu = c["C"] * c["w2"] ** 2 * np.cos(c["w2"] * u) - c["D"] * c["w3"] ** 2 * np.sin(c["w3"] * u)
    z = c["Az"] * (1 - np.cos(c["wz"] * u))
    zu = c["Az"] * c["wz"] * np.sin(c["wz"] * u)
    zuu = c["Az"] * c["wz"] ** 2 * np.cos(c["wz"] * u)
    return np.stack([x, y, z], 1), np.stack([xu, yu, zu], 1), np.stack([xuu, yuu, zuu], 1)


def head_profile(t: np.ndarray, s: SynthSettings) -> tuple[np.ndarray, np.ndarray]:
    """Head angle alpha(t) (rad, alpha(0) = head0) and rate (rad/s): smoothed square-wave rate +-150 deg/s."""
    if not s.rotate:
        return np.full_like(t, s.head0), np.zeros_like(t)

    def series(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        K = 31
        rate, ang = np.zeros_like(tt), np.zeros_like(tt)
        for k in range(1, K + 1, 2):
            sig = np.sinc(k / (K + 2))  # Lanczos factor against Gibbs ringing
            wk = k * np.pi / REVERSAL_S
            rate += sig * (4 / np.pi) / k * np.sin(wk * tt)
            ang += sig * (4 / np.pi) / k * (1.0 - np.cos(wk * tt)) / wk
        return ang, rate

    ang, rate = series(np.asarray(t, dtype=float) + s.head_phase)
    ang0, _ = series(np.array([s.head_phase]))
    return s.head0 + HEAD_RATE * (ang - ang0[0]), HEAD_RATE * rate


def truth(t: np.ndarray, s: SynthSettings) -> dict[str, np.ndarray]:
    """Truth at physical times t (n,) s: R_map_imu, p, v, a (map), omega_imu (body, w.r.t. earth), alpha."""
    u, r, rp = _vehicle_time(t, s)
    X, Xu, Xuu = _path(u, s.speed)
    Rz0 = so3.euler_zyx_to_matrix(0.0, 0.0, s.yaw0)
    p = X @ Rz0.T + np.array([5.0, -3.0, 1.0])
    v = (Xu * r[:, None]) @ Rz0.T
    a = (Xuu * (r * r)[:, None] + Xu * rp[:, None]) @ Rz0.T
    # vehicle attitude: yaw along the path, small analytic pitch/roll (functions of u)
    psi = s.yaw0 + np.arctan2(Xu[:, 1], Xu[:, 0])
    psi_u = (Xu[:, 0] * Xuu[:, 1] - Xu[:, 1] * Xuu[:, 0]) / (Xu[:, 0] ** 2 + Xu[:, 1] ** 2)
    th = 0.03 * np.sin(0.21 * u)
    th_u = 0.03 * 0.21 * np.cos(0.21 * u)
    ph = 0.04 * np.sin(0.33 * u + 1.0)
    ph_u = 0.04 * 0.33 * np.cos(0.33 * u + 1.0)
    psid, thd, phd = psi_u * r, th_u * r, ph_u * r
    w_base = np.stack(
        [
            phd - psid * np.sin(th),
            thd * np.cos(ph) + psid * np.cos(th) * np.sin(ph),
            -thd * np.sin(ph) + psid * np.cos(th) * np.cos(ph),
        ],
        axis=1,
    )
    R_base = so3.euler_zyx_to_matrix(ph, th, psi)
    alpha, alpha_dot = head_profile(t, s)
    Rh = so3.euler_zyx_to_matrix(np.zeros_like(alpha), np.zeros_like(alpha), alpha)
    R = R_base @ Rh
    w_imu = np.einsum("nji,nj->ni", Rh, w_base) + np.stack([0 * alpha, 0 * alpha, alpha_dot], 1)
    return {"R": R, "p": p, "v": v, "a": a, "omega_body": w_imu, "alpha": alpha, "R_base": R_base}


@dataclass
class Synth:
    imu: ImuSamples
    epochs: GnssEpochs
    frame_angles: FrameAngles
    t: np.ndarray  # (n,) physical IMU times s (relative to T0_NS)
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    gyro_bias: np.ndarray  # (n, 3) truth
    accel_bias: np.ndarray
    gyro_scale: np.ndarray  # (3,)
    accel_scale: np.ndarray
    lever: np.ndarray
    cfg: Config
    frame: LocalFrame
    gyro_true: np.ndarray  # error-free readings
    accel_true: np.ndarray


def make_dataset(s: SynthSettings, **cfg_sections: dict) -> Synth:
    rng = np.random.default_rng(s.seed)
    n = int(round(s.duration * s.rate)) + 1
    k = np.arange(n)
    t = k / s.rate
    tr = truth(t, s)
    gyro_true, accel_true = ideal_imu(tr["R"], tr["p"], tr["v"], tr["a"], tr["omega_body"], np.array(ORIGIN))
    bg0 = rng.normal(0, 1e-3, 3) if s.gyro_bias is None else np.array(s.gyro_bias)
    ba0 = rng.normal(0, 2e-2, 3) if s.accel_bias is None else np.array(s.accel_bias)
    sg = rng.normal(0, s.scale_ppm * 1e-6, 3)
    sa = rng.normal(0, s.scale_ppm * 1e-6, 3)
    dt = 1.0 / s.rate
    if s.noise:
        bg = bg0 + np.cumsum(rng.normal(0, s.gyro_rw * np.sqrt(dt), (n, 3)), axis=0)
        ba = ba0 + np.cumsum(rng.normal(0, s.accel_rw * np.sqrt(dt), (n, 3)), axis=0)
        ng = rng.normal(0, s.gyro_density * np.sqrt(s.rate), (n, 3))
        na = rng.normal(0, s.accel_density * np.sqrt(s.rate), (n, 3))
    else:
        bg, ba = np.broadcast_to(bg0, (n, 3)).copy(), np.broadcast_to(ba0, (n, 3)).copy()
        ng = na = np.zeros((n, 3))
    gyro = gyro_true * (1 + sg) + bg + ng
    accel = accel_true * (1 + sa) + ba + na
    delay_ns = int(round(s.delay * 1e9))
    t_ns = T0_NS + delay_ns + (k * int(round(1e9 / s.rate))).astype(np.int64)
    imu = ImuSamples(t_ns=t_ns, gyro=gyro, accel=accel)
    # GNSS
    tg_ns = T0_NS + 31_000_000 + (np.arange(int(s.duration * s.gnss_rate)) * int(round(1e9 / s.gnss_rate))).astype(np.int64)
    tg = (tg_ns - T0_NS) * 1e-9
    keep = tg <= s.duration
    for start, length in s.outages:
        keep &= ~((tg >= start) & (tg < start + length))
    tg_ns, tg = tg_ns[keep], tg[keep]
    tr_g = truth(tg, s)
    lever = np.array(s.lever)
    ant = tr_g["p"] + tr_g["R"] @ lever
    sig = np.array([s.gnss_sigma_h, s.gnss_sigma_h, s.gnss_sigma_v])
    ant = ant + rng.normal(0, 1, ant.shape) * sig
    m = tg.shape[0]
    epochs = GnssEpochs(
        t_ns=tg_ns,
        enu=ant,
        cov=np.broadcast_to(np.diag(sig**2), (m, 3, 3)).copy(),
        quality=np.full(m, QUALITY_FIXED, dtype=np.int8),
        weight=np.ones(m),
        keep=np.ones(m, dtype=bool),
    )
    tf = np.arange(0.0, s.duration, 1.0 / s.frame_rate)
    alpha, _ = head_profile(tf, s)
    frame_angles = FrameAngles(
        t_ns=T0_NS + np.round(tf * 1e9).astype(np.int64), angle=np.angle(np.exp(1j * alpha))
    )
    cfg = replace(
        Config(),
        frame={"origin_lla": list(ORIGIN)},
        imu={
            "gyro.noise_density": s.gyro_density,
            "accel.noise_density": s.accel_density,
            "gyro.bias_random_walk": s.gyro_rw,
            "accel.bias_random_walk": s.accel_rw,
            "gyro.bias_instability": 0.0,
            "accel.bias_instability": 0.0,
            "gyro.turn_on_bias_sigma": 3e-3,
            "accel.turn_on_bias_sigma": 5e-2,
            "gyro.scale_sigma_ppm": 1000.0,
            "accel.scale_sigma_ppm": 1000.0,
            "delay_s": s.delay,
        },
        extrinsics={"l_gnss": [float(x) for x in lever + np.array([0.03, -0.02, 0.02])], "l_gnss_sigma": 0.05},
    )
    for name, values in cfg_sections.items():
        cfg = replace(cfg, **{name: values})
    return Synth(
        imu=imu, epochs=epochs, frame_angles=frame_angles, t=t, R=tr["R"], p=tr["p"], v=tr["v"],
        gyro_bias=bg, accel_bias=ba, gyro_scale=sg, accel_scale=sa, lever=lever, cfg=cfg,
        frame=LocalFrame(list(ORIGIN)), gyro_true=gyro_true, accel_true=accel_true,
    )


def attitude_errors(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """World-frame attitude errors (n, 3) rad: Log(R_true R_est^T); [:, 2] is the heading error."""
    return so3.log(R_true @ np.swapaxes(R_est, -1, -2))
