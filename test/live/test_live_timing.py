"""IMU delay and gyro-z scale from the head's reversals (encoder vs gyro)."""
from __future__ import annotations

import numpy as np
from support.live_streams import stream_arrays

from kls_fusion.live.imu_timing import DelayTracker, ReversalCalibrator, TimingEstimate, fit_reversal
from kls_fusion.sim.analytic_run import SyntheticSettings, head_angle, synthesize


def _stream(run, cal: ReversalCalibrator) -> list:
    return stream_arrays(cal, run.imu.t_ns, run.imu.gyro[:, 2], run.frame_angles.t_ns, run.frame_angles.angle)


def test_fit_reversal_recovers_delay_and_scale() -> None:
    s = SyntheticSettings(duration_s=17.0, seed=4, imu_delay_s=0.0042, gyro_scale_ppm=(0.0, 0.0, -700.0))
    run = synthesize(s)
    tc = run.settings.start_ns + 15 * 10**9
    mi = np.abs(run.imu.t_ns - tc) < 1.6e9
    me = np.abs(run.frame_angles.t_ns - tc) < 1.6e9
    theta = np.unwrap(run.frame_angles.angle[me])
    est = fit_reversal((run.imu.t_ns[mi] - tc) / 1e9, run.imu.gyro[mi, 2], (run.frame_angles.t_ns[me] - tc) / 1e9, theta)
    assert est is not None
    assert abs(est.delay_s - 0.0042) < 1e-4
    # the scale from one reversal is coarse (base yaw-rate wobble leaks in); the engine
    # estimates it as a smoother state instead and uses only the delay from here
    assert abs(est.gyro_z_scale - (1 - 700e-6)) < 300e-6


def test_calibrator_streams_and_fuses_reversals() -> None:
    run = synthesize(SyntheticSettings(duration_s=50.0, seed=6, imu_delay_s=0.003))  # 3.5 s after the 3rd
    ests = _stream(run, ReversalCalibrator())
    assert [e.n_reversals for e in ests] == [1, 2, 3]
    assert abs(ests[-1].delay_s - 0.003) < 1e-4
    assert ests[-1].delay_sigma_s < ests[0].delay_sigma_s


def test_no_reversal_no_estimate() -> None:
    """A constant rotation makes neither delay nor scale observable: nothing is reported."""
    run = synthesize(SyntheticSettings(duration_s=14.0, seed=1))
    assert _stream(run, ReversalCalibrator()) == []
    still = synthesize(SyntheticSettings(duration_s=20.0, seed=1, rotate_head=False))
    assert _stream(still, ReversalCalibrator()) == []


def test_head_angle_profile() -> None:
    s = SyntheticSettings()
    t = np.linspace(0.0, 46.0, 460001)
    rate = np.gradient(head_angle(s, t), t)
    w = np.radians(s.head_rate_deg_s)
    assert np.allclose(rate[(t > 1) & (t < 14)], w, atol=1e-6)
    assert np.allclose(rate[(t > 16) & (t < 29)], -w, atol=1e-6)
    # continuous rate: the largest step is the peak ramp acceleration (w pi / T) times the grid step
    assert np.abs(np.diff(rate)).max() < 1.02 * w * np.pi / s.ramp_s * 1e-4


def test_delay_tracker_takes_an_estimate_only_beyond_3_sigma_and_50_us() -> None:
    est = lambda d, s: TimingEstimate(delay_s=d, delay_sigma_s=s, gyro_z_scale=1.0, gyro_z_scale_sigma=1e-4,
                                      n_reversals=3, t_ns=0)
    assert not DelayTracker.differs(est(0.0031, 1e-4), 0.003)  # 0.1 ms < 3 sigma
    assert DelayTracker.differs(est(0.0035, 1e-4), 0.003)  # 0.5 ms > 3 sigma
    assert not DelayTracker.differs(est(0.00304, 1e-6), 0.003)  # 40 us: below the 50 us floor
    tr = DelayTracker(enabled=False, max_scale_error=0.003)
    tr.add_imu(0, 1.0)
    tr.add_encoder(0, 0.0)
    assert tr.calibrator is None and tr.poll() is None
    tr = DelayTracker(enabled=True, max_scale_error=0.003)
    tr.pending = est(0.004, 1e-4)
    first = tr.calibrator
    tr.clear()
    assert tr.pending is None and tr.take_pending() is None and tr.calibrator is not first
