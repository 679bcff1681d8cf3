"""The live engine on the setups it supports beyond the rotating head: 1 Hz GNSS, 100 Hz
automotive-grade IMU, no encoder; why it does not align, in words; time jumps."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from kls_fusion.config import replace
from kls_fusion.live.engine import ALIGNING, STATE_CODES, TRACKING, WAITING, LiveEngine
from kls_fusion.live.feed import merge_events, pose_errors, run_engine
from kls_fusion.sim.analytic_run import AUTOMOTIVE_IMU, SyntheticRun, SyntheticSettings, synthesize
from kls_fusion.types import GnssFixes, ImuSamples

NS = 1_000_000_000


@lru_cache(maxsize=4)
def _car(duration_s: float = 45.0, seed: int = 1, speed: float = 8.0, wiggle: float = 25.0) -> SyntheticRun:
    """A car without rotating head or encoder: 1 Hz GNSS (2 cm), 100 Hz automotive IMU."""
    return synthesize(SyntheticSettings(duration_s=duration_s, seed=seed, imu_rate_hz=100.0, gnss_rate_hz=1.0,
                                        rotate_head=False, speed=speed, wiggle_amplitude=wiggle,
                                        gnss_sigma_h=0.02, gnss_sigma_v=0.04, **AUTOMOTIVE_IMU))


def _engine(run: SyntheticRun) -> LiveEngine:
    return LiveEngine(replace(run.config, live={"estimate_imu_timing": False}), auto_update=False)


def _rel(run: SyntheticRun, t_ns: np.ndarray) -> np.ndarray:
    return (np.asarray(t_ns) - run.settings.start_ns) / NS


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_aligns_at_1hz_gnss_100hz_automotive_imu_without_encoder(seed: int) -> None:
    """Measured (seeds 1, 2): aligned after 21.2 s, then 4.3 / 4.0 cm RMS, heading 0.80 / 0.71 deg
    RMS.  The gyro's turn-on bias (0.5 deg/s) is estimated by the alignment itself."""
    run = _car(seed=seed)
    eng = _engine(run)
    res = run_engine(eng, run.imu, run.gnss, None, gnss_latency_ns=50_000_000)
    assert len(res.poses) > 0, eng.not_aligned_reason()
    rel = _rel(run, res.poses.t_ns)
    assert rel[0] < 30.0
    err, heading = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    assert np.sqrt(np.mean(err**2)) < 0.1 and err.max() < 0.25
    assert np.degrees(np.sqrt(np.mean(heading**2))) < 1.5
    # between 1 Hz epochs the state is tracking, not dead reckoning
    assert np.all(res.states == STATE_CODES[TRACKING]) and res.health["state"] == TRACKING
    assert res.health["gnss_period_s"] == pytest.approx(1.0)
    assert eng.alignment is not None and eng.alignment.theta is not None
    # the alignment's gyro bias: within 3 sigma of the truth (turn-on draws of the seed)
    rng = np.random.default_rng(seed)
    bg_true = rng.normal(0.0, AUTOMOTIVE_IMU["gyro_turn_on_bias"], 3)
    sig = np.sqrt(np.diag(eng.alignment.cov_full))[12:15]
    assert np.all(np.abs(eng.alignment.theta[3:6] - bg_true) < 3.0 * sig + 2e-4)
    assert res.health["update_failures"] == 0 and res.health["time_jump_resets"] == 0


def test_parked_car_states_why_it_does_not_align() -> None:
    """No motion: heading unobservable; the engine says so with the numbers and the rate."""
    run = _car(duration_s=25.0, speed=0.0, wiggle=0.0)
    eng = _engine(run)
    res = run_engine(eng, run.imu, run.gnss, None, gnss_latency_ns=50_000_000)
    assert len(res.poses) == 0 and eng.state == ALIGNING
    reason = eng.not_aligned_reason()
    assert reason is not None and reason.startswith("not aligned after 25.0 s of IMU: heading sigma ")
    assert "deg above the 2 deg limit" in reason and "(1.0 Hz)" in reason
    assert res.health["alignment"] == reason


def test_no_gnss_or_no_usable_gnss_is_said() -> None:
    run = _car(duration_s=25.0)
    imu = run.imu.select(slice(0, 500))
    eng = _engine(run)
    run_engine(eng, imu, run.gnss.select(slice(0, 0)), None)
    assert eng.state == WAITING and eng.not_aligned_reason() == "not aligned after 5.0 s of IMU: no GNSS fix received"
    bad = GnssFixes(run.gnss.t_ns, run.gnss.lla, run.gnss.cov * 1e4, np.zeros(len(run.gnss), np.int8),
                    run.gnss.cov_type)  # status 0, 2 m: single fixes
    eng = _engine(run)
    run_engine(eng, imu, bad.select(slice(0, 5)), None)
    assert "none of 5 GNSS fixes is usable" in (eng.not_aligned_reason() or "")


def _jumped(run: SyntheticRun, at_s: float, jump_s: float) -> tuple[ImuSamples, tuple[np.ndarray, np.ndarray]]:
    """IMU header stamps moved by jump_s from at_s on; arrival order unchanged."""
    t = run.imu.t_ns.copy()
    t[_rel(run, t) >= at_s] += int(jump_s * NS)
    imu = ImuSamples(t, run.imu.gyro, run.imu.accel)
    order = merge_events(imu, run.gnss, run.frame_angles, imu_arrival_ns=run.imu.t_ns,
                         gnss_arrival_ns=run.gnss.t_ns + 50_000_000, encoder_arrival_ns=run.frame_angles.t_ns)
    return imu, order


@lru_cache(maxsize=2)
def _head_run(head_rate_deg_s: float = 150.0) -> SyntheticRun:
    return synthesize(SyntheticSettings(duration_s=12.0, seed=9, initial_yaw_deg=130.0, head_rate_deg_s=head_rate_deg_s))


@pytest.mark.parametrize(("jump_s", "head_rate"), [(-2.0, 150.0), (2.0, 150.0), (-0.3, 150.0), (0.5, 150.0),
                                                   (0.3, 100.0)])
def test_imu_clock_jump_resets_and_publishes_no_wrong_pose(jump_s: float, head_rate: float) -> None:
    """IMU stamps jump at 6 s of 12 (the GNSS clock does not): the engine resets -- at once
    for a jump back beyond the reorder buffer, forward beyond live.max_time_jump_s, or a
    forward one the head turns by more than 45 deg across (0.5 s at 150 deg/s); after three
    GNSS fixes whose stamps disagree for a smaller forward jump (0.3 s at 100 deg/s, at 9 s:
    aligned at 6.8 s) -- drops the fixes that disagree with the IMU's, and publishes no pose
    after that."""
    run = _head_run(head_rate)
    at_s = 6.0 if head_rate > 100.0 else 9.0
    imu, order = _jumped(run, at_s, jump_s)
    eng = LiveEngine(run.config, auto_update=False)
    res = run_engine(eng, imu, run.gnss, run.frame_angles, order=order)
    h = res.health
    assert h["time_jump_resets"] == 1 and len(eng.time_jumps) == 1
    err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))  # truth at the stamp = physical time before the jump
    rel = _rel(run, res.poses.t_ns)
    before = rel < at_s
    assert before.sum() > 500 and np.all(err[before] < 0.1)
    assert h["state"] in (WAITING, ALIGNING) and eng.gnss_clock_disagrees
    reason = eng.not_aligned_reason() or ""
    assert ("ahead of" if jump_s < 0 else "behind") in reason and "since the reset" in reason
    if jump_s < 0 or jump_s > run.config.live.max_time_jump_s:  # the IMU's stamps say it at once
        assert np.all(before)
        assert eng.time_jumps[0]["topic"] == "IMU" and eng.time_jumps[0]["jump_s"] == pytest.approx(jump_s, abs=0.01)
        assert any(f"jumped {'back' if jump_s < 0 else 'forward'}" in e for e in eng.events)
    elif head_rate * jump_s > 45.0:  # a gap the head turns too far across
        assert np.all(before) and eng.time_jumps[0]["topic"] == "IMU"
        assert any("deg of rotation across it" in e for e in eng.events)
    else:  # a forward jump within the gap the engine bridges: the GNSS stamps say it, 3 fixes later
        assert eng.time_jumps[0]["topic"] == "GNSS" and np.count_nonzero(~before) < 0.6 * 400
        assert any("behind the newest IMU stamp for 3 fixes" in e and "engine reset" in e for e in eng.events)


@pytest.mark.parametrize("gap_s", [2.0, pytest.param(0.5, marks=pytest.mark.slow), 0.15])
def test_imu_dropout(gap_s: float) -> None:
    """An IMU dropout (clocks right) on the head turning at 150 deg/s.  2 s: reset (the GNSS
    stamps run ahead of the silent IMU's); 0.5 s: reset (75 deg of rotation across the gap
    cannot be bridged; bridged, it left the smoother 0.5 m off); either way aligned again
    within 4 s and accurate after.  0.15 s: bridged, no output until the next GNSS fix
    agrees, no reset; accurate throughout."""
    run = synthesize(SyntheticSettings(duration_s=16.0, seed=9, initial_yaw_deg=130.0))
    rel = _rel(run, run.imu.t_ns)
    imu = run.imu.select(~((rel > 6.0) & (rel < 6.0 + gap_s)))
    eng = LiveEngine(run.config, auto_update=False)
    res = run_engine(eng, imu, run.gnss, run.frame_angles, gnss_latency_ns=50_000_000)
    err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    r = _rel(run, res.poses.t_ns)
    after = r > 6.0 + gap_s
    assert eng.state == TRACKING and np.sqrt(np.mean(err[after] ** 2)) < 0.05 and err.max() < 0.1
    if gap_s > 0.3:
        assert res.health["time_jump_resets"] == 1 and res.health["alignments"] == 2
        assert r[after][0] < 6.0 + gap_s + 4.0
        if gap_s < run.config.live.max_time_jump_s:
            assert any("deg of rotation across it" in e for e in eng.events)
    else:
        assert res.health["time_jump_resets"] == 0 and res.health["alignments"] == 1
        assert 6.0 + gap_s < r[after][0] < 6.0 + gap_s + 0.5


def test_dropout_in_the_alignment_window_restarts_it() -> None:
    """No head (7 Hz GNSS, 400 Hz IMU): a 0.5 s dropout inside the alignment window.  The
    window restarts after it (bridged inside the window, the result was 0.25 m RMS off)."""
    run = synthesize(SyntheticSettings(duration_s=16.0, seed=9, initial_yaw_deg=130.0, rotate_head=False))
    rel = _rel(run, run.imu.t_ns)
    imu = run.imu.select(~((rel > 6.0) & (rel < 6.5)))
    eng = LiveEngine(replace(run.config, live={"estimate_imu_timing": False}), auto_update=False)
    res = run_engine(eng, imu, run.gnss, None, gnss_latency_ns=50_000_000)
    err, _ = pose_errors(res.poses, run.truth_at(res.poses.t_ns))
    assert len(err) > 0 and _rel(run, res.poses.t_ns)[0] > 6.5
    assert np.sqrt(np.mean(err**2)) < 0.05 and res.health["time_jump_resets"] == 0


def test_late_burst_is_not_a_jump() -> None:
    """Ten IMU samples 2 s late (transport): dropped and counted, no reset."""
    run = _head_run()
    arr = run.imu.t_ns.copy()
    arr[3000:3010] += 2 * NS
    order = merge_events(run.imu, run.gnss, run.frame_angles, imu_arrival_ns=arr,
                         gnss_arrival_ns=run.gnss.t_ns + 50_000_000)
    res = run_engine(LiveEngine(run.config, auto_update=False), run.imu, run.gnss, run.frame_angles, order=order)
    assert res.health["time_jump_resets"] == 0 and res.health["imu_late"] == 10 and res.health["state"] == TRACKING


def test_bad_max_time_jump_names_the_key() -> None:
    from kls_fusion.errors import ConfigError

    cfg = replace(_head_run().config, live={"max_time_jump_s": 0.0})
    with pytest.raises(ConfigError, match="live.max_time_jump_s"):
        LiveEngine(cfg)
