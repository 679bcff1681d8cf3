"""The live engine's IMU buffer alone: ordered storage, and the trapezoid integration into
GTSAM preintegration against a known motion (rotating head, constant specific force in map)."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.live.imu_buffer import ImuBuffer, ImuNoise, combined_params
from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize

NS = 1_000_000_000
MS = 1_000_000


def test_samples_stay_sorted_duplicates_are_refused_and_pruning_keeps_one_before() -> None:
    buf = ImuBuffer(capacity=4)
    for t in (10, 20, 40, 50, 60):  # beyond the initial capacity
        buf.append(t, np.full(3, t / 10), np.zeros(3))
    assert buf.insert(30, np.full(3, 3.0), np.zeros(3)) and not buf.insert(40, np.zeros(3), np.zeros(3))
    t, g, _ = buf.view()
    assert t.tolist() == [10, 20, 30, 40, 50, 60] and np.allclose(g[:, 0], [1, 2, 3, 4, 5, 6])
    buf.prune_before(45)  # keeps the last sample at or before 45 for interpolation
    assert buf.view()[0].tolist() == [40, 50, 60] and buf.floor == 30
    assert np.allclose(buf.last_gyro(), 6.0) and buf.last_t() == 60
    buf.clear()
    assert len(buf) == 0 and buf.last_gyro() is None


def test_linear_signals_are_read_exactly_with_the_delay() -> None:
    delay = 3 * MS
    buf = ImuBuffer(delay_ns=delay, inv_scale=np.array([1.0, 1.0, 0.5]))
    for k in range(10):
        t = k * 10 * MS
        buf.append(t, np.array([1.0, 2.0, 4.0]) * t / NS, np.array([-1.0, 0.0, 1.0]) * t / NS)
    t_phys = 42 * MS  # raw stamp 45 ms
    a, g = buf.measurement_at(t_phys, buf.inv_scale)
    assert np.allclose(a, [-0.045, 0.0, 0.045]) and np.allclose(g, [0.045, 0.09, 0.09])
    assert np.allclose(buf.raw_gyro_at(t_phys), [0.045, 0.09, 0.18])  # type: ignore[arg-type]


def _head_motion(rate: float, f_map: np.ndarray, rate_hz: float, duration_s: float) -> ImuBuffer:
    """imu turning at ``rate`` rad/s about z from R(0) = I, constant specific force f_map in
    map (no gravity): gyro (0, 0, rate), accel R(t)^T f_map."""
    buf = ImuBuffer()
    for t in np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz):
        R = so3.exp(np.array([0.0, 0.0, rate * t]))
        buf.append(int(round(t * NS)), np.array([0.0, 0.0, rate]), R.T @ f_map)
    return buf


def test_trapezoid_integration_follows_the_rotating_head() -> None:
    """150 deg/s, 400 Hz, 2 s: position from the preintegration within 0.1 mm of the truth
    (also between samples: t0, t1 off the sample grid); averaging the two samples' specific
    forces without rotating them into one frame is millimetres off."""
    import gtsam

    rate, f_map = np.radians(150.0), np.array([0.5, -0.3, 0.2])
    buf = _head_motion(rate, f_map, 400.0, 2.2)
    noise = ImuNoise(*(np.eye(3) * 1e-6,) * 4)
    prm = combined_params(gtsam, np.zeros(3), noise)
    t0, t1 = 0.1013, 2.0031  # physical s, off the 2.5 ms grid
    pim = gtsam.PreintegratedCombinedMeasurements(prm, gtsam.imuBias.ConstantBias())
    w_z = buf.integrate(pim, int(round(t0 * NS)), int(round(t1 * NS)))
    R0 = so3.exp(np.array([0.0, 0.0, rate * t0]))
    dt = t1 - t0
    dp_true = R0.T @ (0.5 * f_map * t1**2 - 0.5 * f_map * t0**2 - f_map * t0 * dt)  # start frame, v0 = f t0
    assert w_z == pytest.approx(rate, rel=1e-12)
    assert pim.deltaTij() == pytest.approx(dt, abs=1e-9)
    assert np.linalg.norm(pim.deltaPij() - dp_true) < 1e-4
    assert np.degrees(np.linalg.norm(so3.log(R0.T @ so3.exp(np.array([0.0, 0.0, rate * t1])) @ pim.deltaRij().matrix().T))) < 1e-6
    # the naive average of the interval's end samples, on the grid from 0 for simplicity
    naive = gtsam.PreintegratedCombinedMeasurements(prm, gtsam.imuBias.ConstantBias())
    t, g, a = buf.view()
    n = int(round(2.0 * 400))
    for k in range(n):
        naive.integrateMeasurement(0.5 * (a[k] + a[k + 1]), g[k], 1.0 / 400.0)
    ref = gtsam.PreintegratedCombinedMeasurements(prm, gtsam.imuBias.ConstantBias())
    buf.integrate(ref, 0, 2 * NS)
    truth = 0.5 * f_map * 4.0
    assert np.linalg.norm(ref.deltaPij() - truth) < 1e-4
    assert np.linalg.norm(naive.deltaPij() - truth) > 1e-3


def test_integration_over_a_synthetic_run_matches_its_truth() -> None:
    """The analytic run's noise-free IMU (gravity, Earth rate ignored at 1 s) over 1 s."""
    import gtsam

    run = synthesize(SyntheticSettings(duration_s=3.0, noise=False, seed=1, imu_delay_s=0.0,
                                       gyro_scale_ppm=(0.0, 0.0, 0.0), accel_scale_ppm=(0.0, 0.0, 0.0),
                                       gyro_turn_on_bias=0.0, accel_turn_on_bias=0.0))
    buf = ImuBuffer()
    for t, g, a in zip(run.imu.t_ns.tolist(), run.imu.gyro, run.imu.accel):
        buf.append(t, g, a)
    from kls_fusion.geometry.earth import earth_rate_enu, gravity_enu
    from kls_fusion.geometry.local_frame import LocalFrame

    frame = LocalFrame(np.array(run.settings.origin_lla))
    t0 = run.settings.start_ns + NS
    t1 = t0 + NS
    p0 = run.truth_at(np.array([t0]))
    grav = gravity_enu(p0.p, frame.origin_lla)[0]
    prm = combined_params(gtsam, grav, ImuNoise(*(np.eye(3) * 1e-6,) * 4), earth_rate_enu(frame.lat0_rad))
    pim = gtsam.PreintegratedCombinedMeasurements(prm, gtsam.imuBias.ConstantBias())
    buf.integrate(pim, t0, t1)
    j0 = int(np.searchsorted(run.truth.t_ns, t0))
    v0 = run.truth_velocity[j0] + (run.truth_velocity[j0 + 1] - run.truth_velocity[j0]) * (
        (t0 - run.truth.t_ns[j0]) / (run.truth.t_ns[j0 + 1] - run.truth.t_ns[j0]))
    nav0 = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(so3.quat_to_matrix(p0.q[0])), p0.p[0]), v0)
    nav1 = pim.predict(nav0, gtsam.imuBias.ConstantBias())
    p1 = run.truth_at(np.array([t1]))
    assert np.linalg.norm(nav1.position() - p1.p[0]) < 2e-3
    R_err = so3.log(so3.quat_to_matrix(p1.q[0]).T @ nav1.attitude().matrix())
    assert np.degrees(np.linalg.norm(R_err)) < 0.01
