"""Truth kinematics and IMU of the simulator: exact derivatives, strapdown consistency, error model."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import earth
from kls_fusion.geometry.so3 import hat, log
from kls_fusion.sim.dataset import SimSettings, imu_samples, prepare_run
from kls_fusion.sim.platforms import PLATFORMS, build_base_trajectory
from kls_fusion.sim.scene import scene_layout
from kls_fusion.sim.sensors import GnssSpec, ImuErrorSpec, draw_gnss_errors, draw_imu_errors
from kls_fusion.sim.trajectory import HeadProfile, TruthTrajectory, euler_body_rates, wrap_angle

ORIGIN = np.array([48.1, 11.6, 520.0])


@pytest.fixture(scope="module")
def layout():
    return scene_layout(3)


def _truth(layout, platform: str, head: HeadProfile | None = None) -> TruthTrajectory:
    base = build_base_trajectory(PLATFORMS[platform], layout, 3)
    return TruthTrajectory(base, head or HeadProfile(theta0=0.4), np.array([0.035, -0.025, 0.0]), ORIGIN)


# ----------------------------------------------------------------------------- head profile


def test_head_profile_rates_are_derivatives_and_reverse_every_period():
    head = HeadProfile(rate=np.radians(150), period=15.0, ramp=0.8, theta0=0.2, first_reversal=15.0)
    t = np.linspace(0.0, 62.0, 20001)
    th, rate, acc = head.angle(t)
    h = 1e-6
    assert np.allclose((head.angle(t + h)[0] - head.angle(t - h)[0]) / (2 * h), rate, atol=1e-6)
    assert np.allclose((head.angle(t + h)[1] - head.angle(t - h)[1]) / (2 * h), acc, atol=1e-4)
    assert th[0] == pytest.approx(0.2)
    w = np.radians(150)
    # constant +-150 deg/s between ramps, sign flips at 15, 30, 45, 60 s
    for tc, sign in ((7.0, 1), (22.0, -1), (37.0, 1), (52.0, -1)):
        assert head.angle(np.array([tc]))[1][0] == pytest.approx(sign * w)
    for tr in (15.0, 30.0, 45.0, 60.0):  # rate crosses zero at the ramp centre, within +-ramp/2
        assert head.angle(np.array([tr]))[1][0] == pytest.approx(0.0, abs=1e-12)
        assert np.all(np.abs(head.angle(np.linspace(tr - 0.4, tr + 0.4, 50))[1]) <= w + 1e-12)
    # the angular acceleration is continuous (raised-cosine ramp): no jumps between samples
    jerk_max = w * (np.pi / 0.8) ** 2
    assert np.max(np.abs(np.diff(acc))) <= jerk_max * (t[1] - t[0]) * 1.001
    # sweeps back and forth: total angle stays bounded
    assert np.ptp(th) < w * 15.0 + 1e-9


def test_head_profile_disabled_is_constant_and_wrap():
    th, rate, acc = HeadProfile(enabled=False, theta0=1.0).angle(np.linspace(0, 100, 7))
    assert np.all(th == 1.0) and np.all(rate == 0) and np.all(acc == 0)
    a = np.array([-np.pi, np.pi, 3 * np.pi + 0.1, -0.5])
    w = wrap_angle(a)
    assert np.all((w >= -np.pi) & (w < np.pi))
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


# ----------------------------------------------------------------------------- kinematics


def test_euler_body_rates_match_numerical_derivative():
    rng = np.random.default_rng(0)
    c0, c1, c2 = rng.normal(size=(3, 5, 3)) * [0.2, 0.2, 1.0]

    def e(t):
        return c0 + c1 * t + c2 * t**2

    t, h = 0.37, 1e-6
    ed, edd = c1 + 2 * c2 * t, 2 * c2
    from kls_fusion.geometry.so3 import euler_zyx_to_matrix

    def R(tt):
        x = e(tt)
        return euler_zyx_to_matrix(x[:, 0], x[:, 1], x[:, 2])

    w, wd = euler_body_rates(e(t), ed, edd)
    w_num = log(np.einsum("nji,njk->nik", R(t - h), R(t + h))) / (2 * h)
    assert np.allclose(w, w_num, atol=1e-7)
    wp, _ = euler_body_rates(e(t + h), c1 + 2 * c2 * (t + h))
    wm, _ = euler_body_rates(e(t - h), c1 + 2 * c2 * (t - h))
    assert np.allclose(wd, (wp - wm) / (2 * h), atol=1e-6)


@pytest.mark.parametrize("platform", ["car", "bike", "foot"])
def test_truth_velocity_acceleration_rate_are_exact_derivatives(layout, platform):
    truth = _truth(layout, platform)
    t = np.concatenate([np.linspace(0.5, truth.t_end - 0.5, 600), np.linspace(14.0, 16.0, 200)])
    k = truth.kinematics(t)
    h = 1e-5
    kp, km = truth.kinematics(t + h), truth.kinematics(t - h)
    assert np.max(np.abs((kp.p - km.p) / (2 * h) - k.v)) < 1e-6
    assert np.max(np.abs((kp.v - km.v) / (2 * h) - k.a)) < 1e-5
    w_num = log(np.einsum("nji,njk->nik", km.R, kp.R)) / (2 * h)
    assert np.max(np.abs(w_num - k.omega)) < 1e-6
    p, R = truth.pose(t)
    assert np.allclose(p, k.p, atol=1e-12) and np.allclose(R, k.R, atol=1e-12)
    # the scanner's hot path (no rotation matrices) agrees with the pose
    d = np.random.default_rng(0).normal(size=(t.size, 3))
    o_map, d_map = truth.imu_to_map(t, np.array([0.1, -0.05, 0.2]), d)
    assert np.allclose(o_map, p + R @ np.array([0.1, -0.05, 0.2]), atol=1e-12)
    assert np.allclose(d_map, np.einsum("nij,nj->ni", R, d), atol=1e-14)
    # base_link is on the rotation axis: p_imu = p_base + R_map_imu r_axis_imu
    pb, Rb = truth.base_pose(t)
    assert np.allclose(pb + np.einsum("nij,j->ni", k.R, truth.r_axis_imu), k.p, atol=1e-12)
    # the head turns about the base z axis: R_base^T R_imu = Rz(theta)
    Rbi = np.einsum("nji,njk->nik", Rb, k.R)
    assert np.allclose(Rbi[:, 2, 2], 1.0) and np.allclose(np.arctan2(Rbi[:, 1, 0], Rbi[:, 0, 0]), wrap_angle(k.theta))


def test_platform_runs_are_realistic(layout):
    expect = {"car": (360, 480, 5.0, 12.0), "bike": (420, 560, 3.0, 7.0), "foot": (320, 440, 1.0, 1.8)}
    for name, (tmin, tmax, vlo, vhi) in expect.items():
        base = build_base_trajectory(PLATFORMS[name], layout, 3)
        assert tmin < base.t_end < tmax, name
        t = np.arange(0.0, base.t_end, 0.05)
        y, yd, ydd = base.evaluate(t)
        speed = np.linalg.norm(yd[:, :2], axis=1)
        moving = speed > 0.5
        assert vlo < np.percentile(speed[moving], 90) < vhi, name
        assert speed.max() < vhi, name
        # static start: at rest (no motion at all) for the first seconds
        assert np.all(speed[t < PLATFORMS[name].static_start_s - 1.5] < 1e-3), name
        assert np.degrees(np.max(np.abs(y[:, 3:5]))) < 20.0  # roll / pitch bounded
        assert len(base.stop_times) >= 1, name
        # the platform stays on its street / sidewalk: walkable surface under it, inside the scene
        x0, x1, y0, y1 = layout.extent
        assert np.all((y[:, 0] > x0) & (y[:, 0] < x1) & (y[:, 1] > y0) & (y[:, 1] < y1))


def test_vibration_is_band_limited(layout):
    """Almost all acceleration / angular-rate power of the head is below 6 Hz."""
    for name in ("car", "bike", "foot"):
        truth = _truth(layout, name)
        t = np.arange(20.0, 120.0, 1 / 400)
        k = truth.kinematics(t)
        f = np.fft.rfftfreq(t.size, 1 / 400)
        win = np.hanning(t.size)[:, None]
        for sig in (k.a, k.omega):
            P = np.sum(np.abs(np.fft.rfft((sig - sig.mean(0)) * win, axis=0)) ** 2, axis=1)
            assert P[f > 6.0].sum() / P.sum() < 2e-3, name
            assert P[f > 12.0].sum() / P.sum() < 1e-4, name


# ----------------------------------------------------------------------------- strapdown


def _strapdown(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, p0, v0, R0):
    """RK4 in the local ENU frame with normal gravity and Earth rate; step 2 dt using the
    middle sample (t must be uniform).  Returns p (m, 3), R (m, 3, 3) at t[::2]."""
    w_ie = earth.earth_rate_enu(np.radians(ORIGIN[0]))

    def deriv(p, v, R, f, w):
        g = earth.gravity_enu(p[None], ORIGIN)[0]
        return v, R @ f - 2 * np.cross(w_ie, v) + g, R @ hat(w) - hat(w_ie) @ R

    p, v, R = p0.copy(), v0.copy(), R0.copy()
    ps, Rs = [p.copy()], [R.copy()]
    h = t[2] - t[0]
    for k in range(0, t.size - 2, 2):
        fa, fm, fb = accel[k], accel[k + 1], accel[k + 2]
        wa, wm, wb = gyro[k], gyro[k + 1], gyro[k + 2]
        k1 = deriv(p, v, R, fa, wa)
        k2 = deriv(p + h / 2 * k1[0], v + h / 2 * k1[1], R + h / 2 * k1[2], fm, wm)
        k3 = deriv(p + h / 2 * k2[0], v + h / 2 * k2[1], R + h / 2 * k2[2], fm, wm)
        k4 = deriv(p + h * k3[0], v + h * k3[1], R + h * k3[2], fb, wb)
        p = p + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        R = R + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
        ps.append(p.copy())
        Rs.append(R.copy())
    return np.array(ps), np.array(Rs)


def _integrate_run(run, t0: float, t1: float, correct: bool):
    samples = imu_samples(run, t0, t1)
    start = run.settings.start_time_ns
    t_phys = (samples.t_ns - start) * 1e-9 - run.imu_errors.delay_s  # physical sampling time
    gyro, accel = samples.gyro, samples.accel
    if correct:
        bg, ba = run.imu_errors.bias_at(t_phys)
        gyro = (gyro - bg) / (1 + run.imu_errors.scale_gyro)
        accel = (accel - ba) / (1 + run.imu_errors.scale_accel)
    k0 = run.truth.kinematics(t_phys[:1])
    p, R = _strapdown(t_phys, gyro, accel, k0.p[0], k0.v[0], k0.R[0])
    p_true, R_true = run.truth.pose(t_phys[::2][: len(p)])
    dp = np.linalg.norm(p - p_true, axis=1)
    dr = np.linalg.norm(log(np.einsum("nji,njk->nik", R_true, R)), axis=1)
    return t_phys[::2][: len(p)] - t_phys[0], dp, dr


@pytest.mark.parametrize("platform", ["car", pytest.param("foot", marks=pytest.mark.slow)])
def test_error_free_imu_integrates_to_the_truth(platform):
    """Strapdown integration of the noise-free IMU (stamps minus the true delay) tracks the truth
    to 0.1 mm over 10 s of motion with the head turning and reversing."""
    run = prepare_run(SimSettings(platform=platform, seed=3, imu_noise=False, static_start_s=1.0),
                      build_mesh=False)
    t, dp, dr = _integrate_run(run, 9.0, 19.0, correct=False)  # includes the reversal at 15 s
    assert t[-1] > 9.9
    assert dp.max() < 1e-4, f"max position error {dp.max():.2e} m"
    assert dr.max() < 1e-7, f"max attitude error {dr.max():.2e} rad"


@pytest.mark.slow  # fast loop: the error-free integration and the white-noise residual test
def test_noisy_imu_integrates_within_its_noise():
    """With the true scale/bias removed, the noisy IMU drifts as its white noise predicts; the
    uncorrected IMU drifts far more (the errors are really in the data)."""
    run = prepare_run(SimSettings(platform="car", seed=3, static_start_s=1.0), build_mesh=False)
    spec = run.imu_spec
    t, dp, dr = _integrate_run(run, 9.0, 19.0, correct=True)
    T = t[-1]
    sig_p = np.hypot(spec.accel_noise_density * T**1.5 / np.sqrt(3),
                     9.81 * spec.gyro_noise_density * T**2.5 / np.sqrt(20))
    assert dp[-1] < 5 * sig_p + 1e-3
    assert dr.max() < 5 * spec.gyro_noise_density * np.sqrt(T)
    _, dp_raw, _ = _integrate_run(run, 9.0, 19.0, correct=False)
    assert dp_raw[-1] > 10 * max(dp[-1], sig_p)


def test_imu_measurement_model_residuals_are_white_noise():
    """meas - ((1 + S) truth(stamp - delay) + b(stamp - delay)) is zero-mean white noise of the
    configured density; evaluated at the stamps instead (delay ignored) it is not."""
    st = SimSettings(platform="bike", seed=5, static_start_s=1.0)
    run = prepare_run(st, build_mesh=False)
    samples = imu_samples(run, 20.0, 30.0)
    ie = run.imu_errors
    t_stamp = (samples.t_ns - st.start_time_ns) * 1e-9
    t_phys = t_stamp - ie.delay_s
    assert ie.delay_s == pytest.approx(0.003)
    f, w = run.truth.imu_truth(t_phys)
    bg, ba = ie.bias_at(t_phys)
    res_g = samples.gyro - ((1 + ie.scale_gyro) * w + bg)
    res_a = samples.accel - ((1 + ie.scale_accel) * f + ba)
    n = res_g.shape[0]
    for res, dens in ((res_g, ie.spec.gyro_noise_density), (res_a, ie.spec.accel_noise_density)):
        sigma = dens * np.sqrt(st.imu_rate_hz)
        assert np.allclose(res.std(axis=0), sigma, rtol=0.04)
        assert np.all(np.abs(res.mean(axis=0)) < 4 * sigma / np.sqrt(n))
        lag1 = np.sum(res[1:] * res[:-1], axis=0) / np.sum(res * res, axis=0)
        assert np.all(np.abs(lag1) < 0.05)
    # scale factors of several hundred ppm, turn-on biases of the configured size
    assert np.all((np.abs(ie.scale_gyro) >= 300e-6) & (np.abs(ie.scale_gyro) <= 800e-6))
    assert np.all((np.abs(ie.scale_accel) >= 300e-6) & (np.abs(ie.scale_accel) <= 800e-6))
    f_s, w_s = run.truth.imu_truth(t_stamp)
    res_wrong = samples.gyro - ((1 + ie.scale_gyro) * w_s + bg)
    assert np.sqrt(np.mean(res_wrong**2)) > 1.5 * np.sqrt(np.mean(res_g**2))


def test_static_imu_reads_gravity_and_earth_rate():
    st = SimSettings(platform="foot", seed=2, imu_noise=False, head_rotation=False, static_start_s=4.0)
    run = prepare_run(st, build_mesh=False)
    s = imu_samples(run, 0.2, 1.5)
    t = (s.t_ns - st.start_time_ns) * 1e-9 - run.imu_errors.delay_s
    _, R = run.truth.pose(t)
    p, _ = run.truth.pose(t)
    g = earth.gravity_enu(p, ORIGIN)
    w_ie = earth.earth_rate_enu(np.radians(ORIGIN[0]))
    assert np.allclose(s.accel, -np.einsum("nji,nj->ni", R, g), atol=1e-7)
    assert np.allclose(s.gyro, np.einsum("nji,j->ni", R, w_ie), atol=1e-9)
    assert np.allclose(np.linalg.norm(s.accel, axis=1), 9.8086, atol=2e-3)  # ~48 deg latitude, 520 m


def test_imu_white_noise_allan_deviation_at_one_second():
    """The simulated white noise has Allan deviation N at tau = 1 s (ARW / VRW of the config)."""
    spec = ImuErrorSpec()
    rate = 100.0
    t = np.arange(0.0, 4000.0, 1 / rate)
    ie = draw_imu_errors(spec, t[-1], np.random.default_rng(1))
    gyro, accel = ie.apply(t, np.zeros((t.size, 3)), np.zeros((t.size, 3)), rate, np.random.default_rng(2))
    m = int(rate)  # tau = 1 s
    for y, N in ((gyro, spec.gyro_noise_density), (accel, spec.accel_noise_density)):
        avg = y[: (y.shape[0] // m) * m].reshape(-1, m, 3).mean(axis=1)
        adev = np.sqrt(0.5 * np.mean(np.diff(avg, axis=0) ** 2, axis=0))
        assert np.allclose(adev, N, rtol=0.08)


def test_gnss_error_model_statistics():
    spec = GnssSpec()
    t = np.arange(0.0, 30000.0, 1 / spec.rate_hz)
    floats = [(10000.0, 5000.0)]
    outages = [(20000.0, 100.0)]
    ge = draw_gnss_errors(spec, t, floats, outages, np.random.default_rng(4))
    fixed = ~ge.floating
    assert np.allclose(ge.error[fixed].std(axis=0), [spec.sigma_h, spec.sigma_h, spec.sigma_v], rtol=0.15)
    fl = ge.floating
    assert np.allclose(ge.error[fl].std(axis=0), np.hypot([spec.sigma_h] * 2 + [spec.sigma_v],
                                                          [spec.float_sigma_h] * 2 + [spec.float_sigma_v]), rtol=0.25)
    # correlated part: autocorrelation at one correlation time ~ fraction * exp(-1)
    e = ge.error[:60000, 0]
    lag = int(spec.tau_s * spec.rate_hz)
    rho = np.mean(e[lag:] * e[:-lag]) / np.mean(e * e)
    assert rho == pytest.approx(spec.correlated_fraction * np.exp(-1), abs=0.1)
    assert not ge.published[(t >= 20000) & (t < 20100)].any() and ge.published[t < 20000].all()
    # reported sigmas follow the mode
    assert np.all(ge.sigma[fixed][:, 0] < 0.02) and np.all(ge.sigma[fl][:, 0] > 0.15)
