"""The live standstill test and its zero-velocity factor: a base that stands while the head turns
(with a reversal, the imu off the axis) and then drives off; the factor's error vanishes for the
imu velocity of a standing base and names a moving one."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.geometry.head import rz
from kls_fusion.live.head_angle import HeadAngleTrack
from kls_fusion.live.imu_buffer import NS, ImuBuffer
from kls_fusion.live.standstill import StandstillFactor

L_BASE_IMU = np.array([0.037, -0.026, 0.0])
RATE = 400.0


def _head_angle(t):
    return 2.6 * np.log(np.cosh(3.0 * (t - 4.0))) / 3.0  # rate 2.6 tanh(3 (t - 4)): a reversal at 4 s


def _feed(moving_after: float, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(10 * RATE)) / RATE
    theta = _head_angle(t)
    rate = np.gradient(theta, t)
    acc = np.gradient(rate, t)
    R_map_imu = rz(theta)  # a level base, the head turning about z
    g_imu = np.einsum("nji,j->ni", R_map_imu, [0.0, 0.0, 9.80665])
    axl = np.cross([0.0, 0.0, 1.0], L_BASE_IMU)
    lever = acc[:, None] * axl + (rate**2)[:, None] * np.cross([0.0, 0.0, 1.0], axl)
    gyro = rate[:, None] * np.array([0.0, 0.0, 1.0]) + rng.normal(0, 1.5e-3, (t.size, 3))
    accel = g_imu + lever + rng.normal(0, 0.01, (t.size, 3))
    moving = t > moving_after
    accel[moving] += rng.normal(0, 0.3, (moving.sum(), 3))  # bumps and vibration of a driving car
    gyro[moving] += rng.normal(0, 0.03, (moving.sum(), 3))
    buf, head = ImuBuffer(), HeadAngleTrack(l_base_imu=L_BASE_IMU)
    t_ns = (t * NS).astype(np.int64) + 10 * NS
    for k in range(0, t.size, 4):  # encoder at 100 Hz
        head.add(int(t_ns[k]), float((theta[k] + np.pi) % (2 * np.pi) - np.pi))
    return t_ns, gyro, accel, buf, head


@pytest.mark.parametrize("moving_after", [6.0, 100.0])
def test_standstill_found_through_a_reversal_and_lost_when_driving(moving_after):
    t_ns, gyro, accel, buf, head = _feed(moving_after)
    cfg = replace(Config(), standstill={"enabled": True}, extrinsics={"l_base_imu": L_BASE_IMU.tolist()})
    det = StandstillFactor(cfg, head, buf)
    verdict = {}
    kf = int(NS / 7)
    nxt = t_ns[0] + kf
    for i in range(len(t_ns)):
        buf.append(int(t_ns[i]), gyro[i], accel[i])
        if t_ns[i] >= nxt + NS // 20:  # keyframes trail the newest sample
            verdict[(nxt - t_ns[0]) / NS] = det.still(int(nxt), np.ones(3))
            buf.prune_before(int(nxt))
            nxt += kf
    times = np.array(sorted(verdict))
    still = np.array([verdict[k] for k in times])
    assert not still[times < 2.0].any()  # min_duration_s (2 s) of a full window first
    end = min(moving_after, 9.5)
    assert still[(times > 3.2) & (times < end)].all()  # through the head's reversal at 4 s
    if moving_after < 10:
        assert not still[times > moving_after + 0.1].any()


def test_the_factor_is_zero_for_a_standing_base():
    import gtsam

    t_ns, gyro, accel, buf, head = _feed(100.0)
    cfg = replace(Config(), standstill={"enabled": True}, extrinsics={"l_base_imu": L_BASE_IMU.tolist()})
    det = StandstillFactor(cfg, head, buf)
    for i in range(len(t_ns)):
        buf.append(int(t_ns[i]), gyro[i], accel[i])
    t = int(t_ns[2400])  # 6 s in
    verdicts = [det.still(int(t_ns[0]) + q * NS // 7, np.ones(3)) for q in range(1, 42)]
    assert not verdicts[0] and all(verdicts[-10:])
    ang, rate = head.angle_rate_at(t)
    R = rz(np.array([ang]))[0]
    v_imu = R @ np.cross([0.0, 0.0, rate], L_BASE_IMU)  # the imu circles the axis
    bias = gtsam.imuBias.ConstantBias()
    for v, small in ((v_imu, True), (v_imu + [0.05, 0.0, 0.0], False)):
        nav = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R), np.zeros(3)), v)
        f = det.factor(1, 2, t, nav, bias, np.ones(3), np.zeros(3))
        assert f is not None
        values = gtsam.Values()
        values.insert(1, nav.pose())
        values.insert(2, v)
        err = np.asarray(f.unwhitenedError(values))
        assert (np.linalg.norm(err) < 0.005) == small  # m/s: gyro noise through the 4 cm lever
