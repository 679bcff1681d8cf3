"""The live engine on synthetic car runs: accuracy against truth, any initial heading, GNSS
outage (with and without vehicle motion constraints), out-of-order and late input, bounded
memory, and that the core needs no ROS."""
from __future__ import annotations

import subprocess
import sys
from functools import lru_cache

import numpy as np
import pytest

from kls_fusion.config import Config, config_from_dict, replace
from kls_fusion.errors import ConfigError
from kls_fusion.live.engine import DEAD_RECKONING, STATE_CODES, LiveEngine, LivePose
from kls_fusion.live.feed import IMU, merge_events, pose_errors, run_engine
from kls_fusion.sim.analytic_run import SyntheticRun, SyntheticSettings, _base_position, _base_rotation, synthesize

NS = 1_000_000_000


@lru_cache(maxsize=4)
def _run(**kw: object) -> SyntheticRun:
    return synthesize(SyntheticSettings(**kw))  # type: ignore[arg-type]


def _rel(run: SyntheticRun, t_ns: np.ndarray) -> np.ndarray:
    return (t_ns - run.settings.start_ns) / NS


@pytest.mark.parametrize("yaw_deg", [pytest.param(-150.0, marks=pytest.mark.slow), 75.0])
def test_tracks_truth_from_any_heading(yaw_deg: float) -> None:
    run = _run(duration_s=50.0 if yaw_deg < 0 else 32.0, seed=3, initial_yaw_deg=yaw_deg)
    eng = LiveEngine(run.config, auto_update=False)
    res = run_engine(eng, run.imu, run.gnss, run.frame_angles, gnss_latency_ns=50_000_000)
    err, heading = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    rel = _rel(run, res.poses.t_ns)
    assert rel[0] < 6.0  # aligned within a few seconds, from whatever heading
    assert np.sqrt(np.mean(err**2)) < 0.05
    late = rel > 20.0
    assert np.degrees(np.sqrt(np.mean(heading[late] ** 2))) < (0.6 if yaw_deg < 0 else 1.0)
    # IMU delay (3 ms) from the reversals, gyro z scale (+600 ppm) as a smoother state
    assert abs(res.health["imu_delay_s"] - 0.003) < 3e-4
    if yaw_deg < 0:
        assert abs(res.health["gyro_z_scale"] - 1.0006) < 3e-4
    assert res.health["update_failures"] == 0
    assert len(res.keyframes) > 6.5 * (run.settings.duration_s - 1) and all(k.gnss for k in res.keyframes[-20:])


def test_gnss_outage_dead_reckoning_and_recovery() -> None:
    run = _run(duration_s=64.0, seed=3, initial_yaw_deg=-150.0, outages=((30.0, 30.0),))
    eng = LiveEngine(run.config, auto_update=False)
    res = run_engine(eng, run.imu, run.gnss, run.frame_angles, with_cov=True, gnss_latency_ns=50_000_000)
    err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    rel = _rel(run, res.poses.t_ns)
    sigma = np.sqrt(res.cov_diag[:, 0:3].sum(axis=1))
    before, end = np.searchsorted(rel, 29.9), np.searchsorted(rel, 59.99)
    during = (rel > 32.0) & (rel < 59.0)
    assert np.all(res.states[during] == STATE_CODES[DEAD_RECKONING])
    assert sigma[end] > 20.0 * sigma[before]  # the covariance grows without GNSS...
    assert np.all(np.diff(sigma[during][::400]) > 0)
    assert err[end] < 3.0 * sigma[end] and err[end] < 2.0  # ...and stays honest
    back = rel > 63.0
    assert np.all(err[back] < 0.05)  # recovered within 3 s of the GNSS coming back
    assert res.health["update_failures"] == 0


def test_out_of_order_input_within_the_buffer() -> None:
    run = _run(duration_s=20.0, seed=5, initial_yaw_deg=20.0)
    rng = np.random.default_rng(0)
    # IMU messages in bursts with up to 50 ms jitter; GNSS 80-180 ms late (< reorder buffer 0.2 s)
    imu_arr = run.imu.t_ns + rng.integers(0, 50_000_000, len(run.imu))
    gnss_arr = run.gnss.t_ns + rng.integers(80_000_000, 180_000_000, len(run.gnss))
    order = merge_events(run.imu, run.gnss, run.frame_angles, imu_arrival_ns=imu_arr, gnss_arrival_ns=gnss_arr)
    shuffled = run_engine(LiveEngine(run.config, auto_update=False), run.imu, run.gnss, run.frame_angles, order=order)
    inorder = run_engine(LiveEngine(run.config, auto_update=False), run.imu, run.gnss, run.frame_angles,
                         gnss_latency_ns=100_000_000)
    h = shuffled.health
    assert h["imu_out_of_order"] > 500 and h["imu_late"] == 0 and h["gnss_late"] == 0
    assert h["gnss_used"] >= inorder.health["gnss_used"] - 1
    err_s, _ = pose_errors(shuffled.poses, run.truth_at(shuffled.poses.t_ns))
    err_i, _ = pose_errors(inorder.poses, run.truth_at(inorder.poses.t_ns))
    assert np.sqrt(np.mean(err_s**2)) < 0.05
    assert abs(np.sqrt(np.mean(err_s**2)) - np.sqrt(np.mean(err_i**2))) < 0.01


def test_late_messages_are_dropped_and_counted() -> None:
    run = _run(duration_s=20.0, seed=5, initial_yaw_deg=20.0)
    imu_arr = run.imu.t_ns.copy()
    late = np.arange(6000, 6010)
    imu_arr[late] += 2 * NS  # 2 s late: older than the last keyframe when they arrive
    gnss_arr = run.gnss.t_ns + 50_000_000
    gnss_arr[100] += 3 * NS
    order = merge_events(run.imu, run.gnss, run.frame_angles, imu_arrival_ns=imu_arr, gnss_arrival_ns=gnss_arr)
    res = run_engine(LiveEngine(run.config, auto_update=False), run.imu, run.gnss, run.frame_angles, order=order)
    assert res.health["imu_late"] == 10 and res.health["gnss_late"] == 1
    err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    assert np.sqrt(np.mean(err**2)) < 0.05


@pytest.mark.slow  # fast loop: test_imu_without_gnss_keeps_memory_bounded
def test_memory_stays_bounded_over_many_keyframes() -> None:
    """GTSAM issues #1452 #1638 #1935 #1976: fixed-lag smoothers grow on long runs.  Here:
    1050 keyframes (100 Hz IMU, 2 s lag to keep the test short), a forced restart every 300."""
    run = _run(duration_s=150.0, seed=8, imu_rate_hz=100.0, encoder_rate_hz=20.0, gnss_rate_hz=7.0)
    cfg = replace(run.config, live={"restart_keyframes": 300, "estimate_imu_timing": False, "lag_s": 2.0})
    eng = LiveEngine(cfg)
    sizes = []
    kinds, idx = merge_events(run.imu, run.gnss, run.frame_angles)
    for n, (k, i) in enumerate(zip(kinds.tolist(), idx.tolist())):
        if k == IMU:
            eng.add_imu(int(run.imu.t_ns[i]), run.imu.gyro[i], run.imu.accel[i])
        elif k == 2:
            eng.add_gnss(run.gnss.select(slice(i, i + 1)))
        else:
            eng.add_frame_angles(run.frame_angles.select(slice(i, i + 1)))
        if n % 2000 == 0 and eng.counters.keyframes > 100:
            sizes.append((*eng.smoother_size(), len(eng._buffer), len(eng._gnss)))
    assert eng.counters.keyframes > 1000 and eng.counters.restarts >= 3
    sizes_a = np.array(sizes)
    lag_keys = 3 * (cfg.live.lag_s * cfg.live.keyframe_rate_hz + 2) + 1
    assert sizes_a[:, 1].max() <= lag_keys  # values
    assert sizes_a[:, 0].max() <= 3 * lag_keys  # factor slots (null slots are reused)
    assert sizes_a[:, 2].max() < 100 and sizes_a[:, 3].max() < 10  # IMU store, GNSS buffer
    assert len(eng.keyframe_log) <= eng.keyframe_log.maxlen  # type: ignore[operator]
    assert eng.health()["update_failures"] == 0


def test_core_imports_without_ros() -> None:
    code = (
        "import sys; sys.modules['rclpy'] = None\n"
        "import kls_fusion.live.engine, kls_fusion.live.feed, kls_fusion.sim.analytic_run\n"
        "assert 'rclpy' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(__import__("pathlib").Path(__file__).parents[2]))


def test_imu_without_gnss_keeps_memory_bounded() -> None:
    run = _run(duration_s=75.0, seed=2, imu_rate_hz=100.0, encoder_rate_hz=10.0)
    eng = LiveEngine(run.config)
    for t, g, a in zip(run.imu.t_ns.tolist(), run.imu.gyro, run.imu.accel):
        assert eng.add_imu(t, g, a) is None
    assert eng.state == "waiting"
    assert len(eng._buffer) <= (run.config.live.alignment.max_s + 2.0) * 100 + 1024


def _car_in_curves_with_outage() -> SyntheticRun:
    """A car in city-like curves (+-60 m wiggles, up to ~1.5 m/s^2 lateral), body pitch
    following the road with +-0.4 deg of suspension pitch, seed 3, GNSS out at 30-60 s."""
    return _run(duration_s=64.0, seed=3, initial_yaw_deg=-150.0, outages=((30.0, 30.0),), wiggle_amplitude=60.0,
                pitch_follows_road=True, roll_pitch_amplitude_deg=0.5)


def _nhc_config(run: SyntheticRun, enabled: bool) -> Config:
    s = run.settings
    # the imu origin from the base origin (on the head's axis, l_base_axis below it), imu axes
    l_base_imu = (np.asarray(s.r_axis_imu) + np.asarray(s.l_base_axis)).tolist()
    return replace(run.config, extrinsics={"l_base_imu": l_base_imu}, live={"nhc.enabled": enabled})


@pytest.mark.slow  # fast loop: test_live_factors checks the velocity-constraint factor
def test_vehicle_motion_constraints_reduce_outage_drift() -> None:
    run = _car_in_curves_with_outage()
    end_err, sigma_end, engines = {}, {}, {}
    t_end = run.settings.start_ns + int(59.99 * NS)
    for enabled in (False, True):
        eng = LiveEngine(_nhc_config(run, enabled), auto_update=False)
        last: list[LivePose] = []  # the last pose of the outage (covariance computed for it only)

        def keep(pose: LivePose) -> None:
            if pose.t_ns <= t_end:
                last[:] = [pose]

        res = run_engine(eng, run.imu, run.gnss, run.frame_angles, gnss_latency_ns=50_000_000, on_pose=keep)
        err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
        rel = _rel(run, res.poses.t_ns)
        end = np.searchsorted(res.poses.t_ns, last[-1].t_ns)
        end_err[enabled] = err[end]
        sigma_end[enabled] = np.sqrt(np.trace(last[-1].cov[0:3, 0:3]))
        engines[enabled] = eng
        assert res.health["update_failures"] == 0
        assert np.all(err[rel > 63.0] < 0.05)  # recovered either way
        if enabled:  # an NHC factor at (nearly) every keyframe, with GNSS and without
            assert res.health["nhc_factors"] >= res.health["keyframes"] - 40
        else:
            assert res.health["nhc_factors"] == 0
    # measured: 2.27 m without, 1.18 m with the constraints (one point after 30 s of outage:
    # the ratio moves by +-0.1 with the initial state)
    assert end_err[True] < 0.6 * end_err[False]
    assert end_err[True] < 3.0 * sigma_end[True]  # the covariance stays honest with them
    assert sigma_end[True] < sigma_end[False]
    # base_link from the encoder: the imu origin sits at l_base_imu (imu axes) from it
    eng = engines[True]
    pose = eng.last_pose
    assert pose is not None
    p_base, R_map_base = eng.base_pose(pose)  # type: ignore[misc]
    t = (pose.t_ns - run.settings.start_ns) / NS
    assert np.linalg.norm(p_base - _base_position(run.settings, np.array([t]))[0]) < 0.05
    R_true = _base_rotation(run.settings, np.array([t]))[0]
    assert np.degrees(np.arccos(np.clip((np.trace(R_true.T @ R_map_base) - 1.0) / 2.0, -1.0, 1.0))) < 0.5


@pytest.mark.parametrize(("key", "value", "match"), [
    ("sigma_lateral_mps", 0.0, "must be positive"),
    ("sigma_vertical_mps", -0.1, "must be positive"),
    ("min_speed_mps", -1.0, "must not be negative"),
    ("point_base", [0.1, 0.2], "expected 3 numbers"),
    ("enabled", "yes", "expected true/false"),
])
def test_bad_nhc_config_names_the_key(key: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=rf"'live\.nhc\.{key}'.*{match}"):
        config_from_dict({"live": {"nhc": {key: value}}})
