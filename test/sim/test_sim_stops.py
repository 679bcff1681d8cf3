"""Scheduled stops: the base stands still for the scheduled time while the head keeps turning."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.errors import ConfigError
from kls_fusion.sim.dataset import SimSettings, prepare_run


def _still_runs(t: np.ndarray, speed: np.ndarray) -> list[tuple[float, float]]:
    still = speed < 1e-3
    d = np.diff(np.concatenate([[0], still.astype(int), [0]]))
    return [(float(t[a]), float(t[b - 1])) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1))]


@pytest.mark.parametrize("n", [1, 2])
def test_scheduled_stops_hold_the_base_while_the_head_turns(n):
    run = prepare_run(SimSettings(platform="car", duration=150.0, stops=n, stop_s=20.0, seed=3), build_mesh=False)
    t = np.arange(0.0, run.duration_s, 0.05)
    k = run.truth.kinematics(t)
    base_speed = np.linalg.norm(np.gradient(k.p_base, t, axis=0), axis=1)
    runs = [r for r in _still_runs(t, base_speed) if r[0] > 6.0 and r[1] < run.duration_s - 1.0]
    assert len(runs) == n
    assert len(run.truth.base.stop_times) == n
    for (a, b), start in zip(runs, run.truth.base.stop_times):
        assert 16.0 < b - a < 21.0  # the hold less the smoothed braking / start ramps
        assert abs(a - start) < 1.0
        inside = (t > a + 1.0) & (t < b - 1.0)
        assert np.mean(np.abs(k.theta_dot[inside]) > 2.5) > 0.8  # the head keeps rotating (150 deg/s, reversals)
        assert np.mean(np.linalg.norm(k.v[inside], axis=1) > 1e-3) > 0.8  # the imu, off the axis, circles it
    # the stops split the drive evenly (within the braking time)
    starts = np.array([a for a, _ in runs])
    drive = np.diff(np.concatenate([[5.0], starts - 20.0 * np.arange(n)]))
    assert np.ptp(drive) < 8.0


def test_too_many_stops_for_the_run_are_refused():
    with pytest.raises(ConfigError, match="stops"):
        prepare_run(SimSettings(platform="car", duration=60.0, stops=3, stop_s=20.0), build_mesh=False)
    with pytest.raises(ConfigError, match="stop"):
        SimSettings(platform="car", stops=-1)
