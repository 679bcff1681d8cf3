"""Standstill detection on synthetic drives with known stops, a head that keeps turning and a creeping
vehicle only the GNSS can tell from a standing one."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.inertial.standstill import StandstillOptions, detect_standstill, intervals

NS = 1_000_000_000
STOPS = [(10.0, 20.0), (35.0, 42.5)]


def _drive(seed: int, creep: float = 0.0, tilt_deg: float = 0.0):
    rng = np.random.default_rng(seed)
    rate = 400.0
    t = np.arange(int(60 * rate)) / rate
    stop = np.zeros(t.size, dtype=bool)
    for a, b in STOPS:
        stop |= (t >= a) & (t < b)
    # head: +-2.6 rad/s reversing every 15 s (smooth ramps), also at the stops
    head = 2.6 * np.tanh(3.0 * np.sin(2 * np.pi * t / 30.0))
    gyro = rng.normal(0, 1.5e-3, (t.size, 3))  # MEMS white noise at 400 Hz
    axis = np.array([np.sin(np.radians(tilt_deg)), 0.0, np.cos(np.radians(tilt_deg))])
    gyro += head[:, None] * axis
    accel = rng.normal(0, 0.01, (t.size, 3))
    accel[:, 2] += 9.81
    moving = ~stop
    # in motion: turns, pitch/roll from the road, vibration and bumps
    gyro[moving, 2] += 0.2 * np.sin(2 * np.pi * t[moving] / 7.0)
    gyro[moving, :2] += rng.normal(0, 0.03, (moving.sum(), 2))
    accel[moving] += rng.normal(0, 0.3, (moving.sum(), 3))
    # at a stop with the engine running: small vibration
    accel[stop] += rng.normal(0, 0.02, (stop.sum(), 3))
    speed = np.where(stop, creep, 8.0)
    pos = np.cumsum(speed) / rate
    g_idx = np.arange(0, t.size, int(rate / 7))
    enu = np.stack([pos[g_idx], np.zeros(g_idx.size), np.zeros(g_idx.size)], axis=1) + rng.normal(0, 0.01, (g_idx.size, 3))
    t_ns = (t * NS).astype(np.int64)
    return t_ns, gyro, accel, head, t_ns[g_idx], enu, stop


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_stops_found_while_the_head_turns(seed):
    t_ns, gyro, accel, head, gt, ge, stop = _drive(seed)
    mask, runs = detect_standstill(t_ns, gyro, accel, encoder_rate=head, gnss_t_ns=gt, gnss_enu=ge)
    assert len(runs) == 2
    for (a, b), (ta, tb) in zip(runs, STOPS):
        assert abs(a / NS - ta) < 0.7 and abs(b / NS - tb) < 0.7
    assert not mask[~stop].any() or mask[~stop].mean() < 0.01  # edges only
    assert mask[stop].mean() > 0.85


@pytest.mark.parametrize("given_axis", [True, False])
def test_a_tilted_axis(given_axis):
    t_ns, gyro, accel, head, gt, ge, stop = _drive(4, tilt_deg=0.5)
    axis = np.array([np.sin(np.radians(0.5)), 0.0, np.cos(np.radians(0.5))]) if given_axis else None
    mask, runs = detect_standstill(t_ns, gyro, accel, encoder_rate=head, axis_imu=axis, gnss_t_ns=gt, gnss_enu=ge)
    assert len(runs) == 2 and mask[stop].mean() > 0.85 and mask[~stop].mean() < 0.01


def test_without_the_encoder_the_turning_head_is_not_a_standstill():
    t_ns, gyro, accel, head, gt, ge, _ = _drive(1)
    _, runs = detect_standstill(t_ns, gyro, accel, encoder_rate=None)
    covered = sum(b - a for a, b in runs) / NS
    assert covered < 0.5 * sum(b - a for a, b in STOPS)  # only while the head's rate is near constant


def test_a_creeping_vehicle_is_told_apart_by_the_gnss():
    t_ns, gyro, accel, head, gt, ge, stop = _drive(2, creep=0.3)
    _, imu_only = detect_standstill(t_ns, gyro, accel, encoder_rate=head)
    assert len(imu_only) == 2  # the IMU cannot see a smooth 0.3 m/s
    _, with_gnss = detect_standstill(t_ns, gyro, accel, encoder_rate=head, gnss_t_ns=gt, gnss_enu=ge)
    assert with_gnss == []


def test_short_runs_dropped_and_interval_helper():
    t = np.arange(100, dtype=np.int64) * (NS // 10)
    m = np.zeros(100, dtype=bool)
    m[10:15] = True  # 0.4 s
    m[40:80] = True  # 3.9 s
    assert intervals(m, t, 2.0) == [(int(t[40]), int(t[79]))]
    assert intervals(np.zeros(100, dtype=bool), t, 1.0) == []
    mask, runs = detect_standstill(t[:2], np.zeros((2, 3)), np.zeros((2, 3)), options=StandstillOptions())
    assert runs == [] and not mask.any()


@pytest.mark.parametrize("sense", [1.0, -1.0])
def test_lever_accelerations_of_an_off_axis_imu_through_reversals(sense):
    """A standing base, the imu 4.5 cm off the axis: the head's tangential (reversals) and centripetal
    accelerations are removed whichever way the head turns fastest."""
    rng = np.random.default_rng(5)
    t = np.arange(int(30 * 400)) / 400.0
    theta = sense * 2.6 * np.log(np.cosh(3.0 * (t - 10.0))) / 3.0  # reversal at 10 s, ~10 rad/s^2 peak
    rate = np.gradient(theta, t)
    rate[t > 20.0] *= 1.02  # the fastest sample on the side of sense
    acc = np.gradient(rate, t)
    lever = np.array([0.037, -0.026, 0.0])
    axl = np.cross([0.0, 0.0, 1.0], lever)
    # a 2 deg slope: specific force (0, 0.3, 9.8) in base axes, Rz(theta)^T of it in imu axes
    g_imu = np.column_stack([0.3 * np.sin(theta), 0.3 * np.cos(theta), np.full(t.size, 9.8)])
    accel = g_imu + acc[:, None] * axl + (rate**2)[:, None] * np.cross([0.0, 0.0, 1.0], axl)
    accel += rng.normal(0, 0.01, accel.shape)
    gyro = rate[:, None] * np.array([0.0, 0.0, 1.0]) + rng.normal(0, 1.5e-3, (t.size, 3))
    t_ns = (t * NS).astype(np.int64)
    mask, runs = detect_standstill(t_ns, gyro, accel, encoder_rate=rate, l_base_imu=lever, encoder_angle=theta)
    assert len(runs) == 1 and mask.mean() > 0.97
