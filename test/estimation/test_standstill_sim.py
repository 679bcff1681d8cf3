"""Standstill intervals of a simulated car with two scheduled 20 s stops (the head keeps turning and
reversing, the imu sits off the axis, the configured IMU delay and axis tilt are the nominal zeros)
against the simulator's truth: precision and recall per sample."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import config_from_dict, replace
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.estimation.inertial.standstill import intervals, standstill_intervals
from kls_fusion.sim.dataset import SimSettings, imu_samples, nominal_config_dict, prepare_run
from kls_fusion.types import FrameAngles

NS = 1_000_000_000


@pytest.fixture(scope="module", params=[1, 3])
def stop_run(request):
    # seed 1: a head reversal inside the first stop, turning the head from +150 to -150 deg/s
    run = prepare_run(SimSettings(platform="car", duration=150.0, stops=2, stop_s=20.0, seed=request.param),
                      build_mesh=False)
    imu = imu_samples(run, 0.0, run.duration_s)
    start = int(run.settings.start_time_ns)
    te = np.arange(0, int(run.duration_s * NS), NS // 100)
    theta = run.truth.head.angle(te * 1e-9)[0]
    frames = FrameAngles(t_ns=te + start, angle=np.angle(np.exp(1j * theta)))
    t = np.arange(0.0, run.duration_s, 0.01)
    k = run.truth.kinematics(t)
    speed = np.linalg.norm(np.gradient(k.p_base, t, axis=0), axis=1)
    truth = intervals(speed < 1e-3, (t * NS).astype(np.int64) + start, 2.0)
    p, R = run.truth.pose(t[::14])
    rng = np.random.default_rng(0)
    enu = p + R @ run.calibration.l_gnss + rng.normal(0, 0.01, (len(p), 3))
    n = len(enu)
    epochs = GnssEpochs((t[::14] * NS).astype(np.int64) + start, enu, np.broadcast_to(np.eye(3) * 1e-4, (n, 3, 3)),
                        np.full(n, 4, np.int8), np.ones(n), np.ones(n, bool))
    cfg = replace(config_from_dict(nominal_config_dict(run)), standstill={"enabled": True})
    return run, imu, frames, epochs, truth, cfg


def _scores(found, truth, t_ns):
    got = found.covering(t_ns)
    true = np.zeros(len(t_ns), bool)
    for a, b in truth:
        true |= (t_ns >= a) & (t_ns <= b)
    precision = np.count_nonzero(got & true) / max(np.count_nonzero(got), 1)
    recall = np.count_nonzero(got & true) / np.count_nonzero(true)
    return precision, recall


@pytest.mark.parametrize("gnss", [False, True])
def test_stops_of_a_simulated_car_against_the_truth(stop_run, gnss):
    run, imu, frames, epochs, truth, cfg = stop_run
    assert len(truth) == 3  # the static start and the two stops
    found = standstill_intervals(imu, frames, epochs if gnss else None, cfg)
    assert found.encoder and len(found.intervals) == 3
    precision, recall = _scores(found, truth, imu.t_ns)
    assert precision > 0.995  # no moving sample (the base below 1 mm/s) is called a standstill
    assert recall > 0.8  # the 0.5 s margins at both ends of each stop are not counted
    for (a, b), (ta, tb) in zip(found.intervals, truth):
        assert ta - 0.2 * NS <= a and b <= tb + 0.2 * NS


def test_without_the_encoder_the_head_reversals_break_the_stops(stop_run):
    run, imu, frames, epochs, truth, cfg = stop_run
    with_enc = standstill_intervals(imu, frames, None, cfg)
    without = standstill_intervals(imu, None, None, cfg)
    assert not without.encoder
    assert len(without.intervals) > len(with_enc.intervals)  # each reversal at a stop splits it
    assert _scores(without, truth, imu.t_ns)[1] < _scores(with_enc, truth, imu.t_ns)[1]
