"""Zero-velocity and zero-rate updates in the Kalman filter (step 2): a 20 s standstill with the head
turning and a 12 s GNSS outage inside it; the updates hold the smoothed velocity near zero and the
position, and the zero-rate updates give the gyro bias."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from kls_fusion.config import replace
from kls_fusion.estimation.inertial.kalman import KalmanWarning, kalman_initialise
from kls_fusion.estimation.inertial.standstill import standstill_intervals
from kls_fusion.sim.kalman_synth import T0_NS, SynthSettings, make_dataset


@pytest.fixture(scope="module")
def standing():
    d = make_dataset(SynthSettings(duration=30.0, static_s=20.0, outages=[(4.0, 12.0)], seed=1))
    cfg = replace(d.cfg, standstill={"enabled": True})
    st = standstill_intervals(d.imu, d.frame_angles, d.epochs, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", KalmanWarning)
        plain = kalman_initialise(d.imu, d.epochs, d.frame_angles, cfg, d.frame)
        zupt = kalman_initialise(d.imu, d.epochs, d.frame_angles, cfg, d.frame, standstill=st)
    return d, st, plain, zupt


def _errors(d, res, lo, hi):
    t = (res.poses.t_ns - T0_NS) * 1e-9
    m = (t > lo) & (t < hi)
    p = np.column_stack([np.interp(t[m], d.t, d.p[:, k]) for k in range(3)])
    v = np.column_stack([np.interp(t[m], d.t, d.v[:, k]) for k in range(3)])
    return (np.linalg.norm(res.poses.p[m] - p, axis=1).max(),
            np.sqrt(np.mean(np.sum((res.velocity[m] - v) ** 2, axis=1))))


def test_zero_velocity_updates_hold_a_standing_filter(standing):
    d, st, plain, zupt = standing
    assert len(st.intervals) == 1
    a, b = ((np.array(st.intervals[0]) - d.imu.t_ns[0]) * 1e-9)
    assert a < 1.0 and 18.5 < b < 20.0
    assert zupt.stats["zupt_nodes"] > 50 and "zupt_nodes" not in plain.stats
    p0, v0 = _errors(d, plain, 4.0, 16.0)
    p1, v1 = _errors(d, zupt, 4.0, 16.0)
    assert v1 < 0.5 * v0 and v1 < 0.003  # m/s
    assert p1 < p0


def test_zero_rate_updates_give_the_gyro_bias_at_standstill(standing):
    d, st, plain, zupt = standing
    assert zupt.stats["zaru"]
    t = (zupt.poses.t_ns - T0_NS) * 1e-9
    m = (t > 8.0) & (t < 18.0)
    truth = np.column_stack([np.interp(t[m], d.t, d.gyro_bias[:, k]) for k in range(3)])
    err0 = np.sqrt(np.mean((plain.gyro_bias[m] - truth) ** 2, axis=0))
    err1 = np.sqrt(np.mean((zupt.gyro_bias[m] - truth) ** 2, axis=0))
    assert np.all(err1 < 0.5 * err0) and np.all(err1 < 1e-4)  # rad/s; measured 2-3e-5 against 1-5e-4
