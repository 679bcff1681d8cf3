"""Simulator variants: per-seed mounts, noise levels, GNSS error models, IMU tilt, the automotive platform.

Every randomization is drawn from the seed, the truth files describe the data, and the config
written next to the bag stays the nominal (datasheet / CAD) one.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as hs

from kls_fusion.config import load_config
from kls_fusion.errors import ConfigError
from kls_fusion.evaluation.gnss_datum import read_gnss_datum
from kls_fusion.geometry.so3 import log
from kls_fusion.io.bags import BagReader
from kls_fusion.io.sensor_data import iter_scans, load_sensor_data
from kls_fusion.sim.dataset import (
    SimSettings,
    cached_scene,
    imu_samples,
    nominal_config_dict,
    prepare_run,
    simulate,
    truth_calibration_dict,
)
from kls_fusion.sim.scene import point_plane_distance
from kls_fusion.sim.sensors import GnssErrorModel, draw_gnss_model_errors
from kls_fusion.sim.variants import axes_matrix, draw_variation, scanner_permutations

SEED = 4
SMALL = {"points_per_second": 30_000.0, "reference_cloud": False, "write_scene": False}


def _run(**kw):
    kw.setdefault("platform", "car")
    kw.setdefault("duration", 20.0)
    return prepare_run(SimSettings(**kw), build_mesh=False)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(log(R))))


# ----------------------------------------------------------------------------- seeds


def test_random_variant_is_drawn_from_the_seed():
    a, b = _run(seed=3, variant="random"), _run(seed=3, variant="random")
    c = _run(seed=5, variant="random")
    assert a.variation.to_dict() == b.variation.to_dict()
    for x, y in ((a.calibration.M_scanner, b.calibration.M_scanner), (a.calibration.l_gnss, b.calibration.l_gnss),
                 (a.imu_errors.gyro_bias, b.imu_errors.gyro_bias), (a.gnss_errors.error, b.gnss_errors.error),
                 (a.gnss_errors.sigma, b.gnss_errors.sigma)):
        assert np.array_equal(x, y)
    ia, ib = imu_samples(a, 0.0, 1.0), imu_samples(b, 0.0, 1.0)
    assert np.array_equal(ia.t_ns, ib.t_ns) and np.array_equal(ia.gyro, ib.gyro) and np.array_equal(ia.accel, ib.accel)
    # another seed draws everything anew
    assert a.variation.noise_factor != c.variation.noise_factor
    assert not np.allclose(a.calibration.l_gnss, c.calibration.l_gnss)
    assert not np.allclose(a.calibration.l_scanner, c.calibration.l_scanner)
    assert a.variation.imu_delay_s != c.variation.imu_delay_s
    assert not np.allclose(a.imu_errors.scale_gyro, c.imu_errors.scale_gyro)
    assert not np.array_equal(a.gnss_errors.error, c.gnss_errors.error)
    # the platforms of one seed draw differently too
    assert _run(seed=3, variant="random", platform="bike").variation.noise_factor != a.variation.noise_factor


def test_draws_cover_their_ranges_over_seeds():
    runs = [_run(seed=s, variant="random", duration=5.0) for s in range(1, 13)]
    noise = np.array([r.variation.noise_factor for r in runs])
    assert noise.min() >= 1.0 and noise.max() <= 30.0 and noise.max() / noise.min() > 3
    assert len({r.variation.gnss.kind for r in runs}) >= 3
    assert len({tuple(r.variation.boresight_nominal_deg) for r in runs}) >= 5
    taus = [r.variation.gnss.tau_s for r in runs]
    assert min(taus) >= 30.0 and max(taus) <= 300.0
    delays = np.array([r.variation.imu_delay_s for r in runs])
    assert np.all(np.abs(delays) <= 0.025) and delays.std() > 0.003
    scales = np.concatenate([r.imu_errors.scale_gyro for r in runs]) * 1e6
    assert np.all(np.abs(scales) <= 2500.0) and 400.0 < scales.std() < 1500.0
    assert all(r.variation.axis_tilt_deg == 0.0 and r.truth.R_head_imu is None for r in runs)  # only when asked


def test_nominal_variant_is_the_default_and_unchanged():
    d, n = _run(seed=2), _run(seed=2, variant="nominal")
    assert d.variation.to_dict() == n.variation.to_dict() and d.variation.variant == "nominal"
    assert d.variation.noise_factor == 1.0 and d.variation.gnss.kind == "rtk" and d.imu_errors.delay_s == 0.003
    assert np.array_equal(d.calibration.M_scanner, n.calibration.M_scanner) and d.calibration.axes is None
    s = np.abs(d.imu_errors.scale_gyro) * 1e6
    assert np.all((s >= 300) & (s <= 800))
    assert d.imu_spec.gyro_noise_density == pytest.approx(np.radians(0.2) / 60)


# ----------------------------------------------------------------------------- mounts and config


@pytest.mark.parametrize("seed", [1, 2, 3, 7])
def test_config_stays_nominal_and_truth_holds_the_permutation(seed):
    rnd, nom = _run(seed=seed, variant="random"), _run(seed=seed)
    c_r, c_n = nominal_config_dict(rnd), nominal_config_dict(nom)
    bore = rnd.variation.boresight_nominal_deg
    assert np.all(np.mod(bore, 90.0) == 0.0)
    assert c_r["extrinsics"]["boresight_rpy_deg"] == bore.tolist()
    c_r["extrinsics"]["boresight_rpy_deg"] = c_n["extrinsics"]["boresight_rpy_deg"]
    assert c_r == c_n  # datasheet noise, CAD lever arms, the same priors: only the design's boresight differs
    P = axes_matrix(bore)
    cal = rnd.calibration
    truth = truth_calibration_dict(rnd)
    assert np.array_equal(np.array(truth["extrinsics"]["scanner_axes"]), P)
    assert np.allclose(truth["extrinsics"]["M_scanner"], cal.M_scanner)
    err = _angle_deg(P.T @ cal.M_scanner)
    assert 0.0 < err < 2.5 * 0.5 * np.sqrt(3) + 1e-9  # within 2.5 sigma of the 0.5 deg prior per axis
    assert np.allclose(np.degrees(log(P.T @ cal.M_scanner)), truth["extrinsics"]["boresight_error_deg"])
    # lever arms: nominal + an error at the prior sigma or less
    for true_l, nom_l, sigma in ((cal.l_gnss, rnd.nominal.l_gnss, 0.05), (cal.l_scanner, rnd.nominal.l_scanner, 0.005)):
        assert np.all(np.abs(true_l - nom_l) <= 2.5 * sigma) and np.any(true_l != nom_l)
    assert truth["variant"]["variant"] == "random" and truth["imu"]["delay_s"] == pytest.approx(rnd.variation.imu_delay_s)
    assert truth["imu"]["noise_factor"] == pytest.approx(rnd.variation.noise_factor)


def test_all_24_axis_permutations():
    perms = scanner_permutations()
    mats = [axes_matrix(r) for r in perms]
    assert len(perms) == 24 and np.array_equal(mats[0], np.eye(3))
    for M in mats:
        assert np.allclose(M @ M.T, np.eye(3)) and np.isclose(np.linalg.det(M), 1.0)
        assert set(np.unique(M)) <= {-1.0, 0.0, 1.0}
    assert len({M.tobytes() for M in mats}) == 24


def test_permuted_scanner_points_lie_on_the_scene_with_the_true_mount(tmp_path):
    scene = cached_scene(SEED)
    st = SimSettings(platform="car", duration=1.5, seed=SEED, variant="random", boresight_nominal_deg=(0.0, 90.0, -90.0),
                     save_point_truth=True, **SMALL)
    res = simulate(st, tmp_path / "run", scene=scene)
    cfg = load_config(res.config_path)
    assert cfg.extrinsics.boresight_rpy_deg == [0.0, 90.0, -90.0]
    P = axes_matrix([0.0, 90.0, -90.0])
    assert _angle_deg(P.T @ res.calibration.M_scanner) < 1.5
    scans = list(iter_scans(res.bag_path, cfg))
    t = np.concatenate([s.t_ns for s in scans])
    xyz = np.concatenate([s.xyz for s in scans])
    pt = np.load(res.truth_dir / "points.npz")

    def georef(M):
        p, R = res.truth.pose((t - st.start_time_ns) * 1e-9)
        return p + np.einsum("nij,nj->ni", R, xyz @ M.T + res.calibration.l_scanner)

    d = point_plane_distance(scene, georef(res.calibration.M_scanner), pt["triangle"])
    assert np.sqrt(np.mean(d**2)) < 1.05 * st.range_noise
    # the same beams as an unpermuted scanner: the data are in the scanner's own axes
    d_id = point_plane_distance(scene, georef(np.eye(3)), pt["triangle"])
    assert np.sqrt(np.mean(d_id**2)) > 0.5
    assert 0.4 < res.n_points / res.n_pulses < 0.9


# ----------------------------------------------------------------------------- IMU


def test_imu_at_rest_reads_the_drawn_bias_scale_and_noise_level():
    run = _run(seed=6, variant="random", duration=5.0)
    v, ie = run.variation, run.imu_errors
    s = imu_samples(run, 0.2, 3.5)  # the car stands still for its first seconds
    t_phys = (s.t_ns - run.settings.start_time_ns) * 1e-9 - v.imu_delay_s
    # stamps = physical sample times (on the 400 Hz grid) + the drawn delay
    k = t_phys * run.settings.imu_rate_hz
    assert np.allclose(k, np.round(k), atol=1e-5)
    f, w = run.truth.imu_truth(t_phys)
    assert np.abs(run.truth.base.evaluate(t_phys, order=1)[1][:, :3]).max() < 1e-6  # the base at rest, the head turns
    bg, ba = ie.bias_at(t_phys)
    rg = s.gyro - w * (1.0 + ie.scale_gyro) - bg
    ra = s.accel - f * (1.0 + ie.scale_accel) - ba
    sheet = run.datasheet_imu
    for r, density in ((rg, sheet.gyro_noise_density), (ra, sheet.accel_noise_density)):
        sd = r.std(axis=0)
        assert np.allclose(sd, v.noise_factor * density * np.sqrt(run.settings.imu_rate_hz), rtol=0.06)
        assert np.all(np.abs(r.mean(axis=0)) < 4 * sd / np.sqrt(len(r)))
    # the mean reading is the drawn turn-on bias (plus its slow drift) on top of the scaled true rate
    gyro_bias = (s.gyro - w * (1.0 + ie.scale_gyro)).mean(axis=0)
    assert np.allclose(gyro_bias, ie.turn_on_gyro, atol=4 * rg.std() / np.sqrt(len(rg)) + 1e-4)
    assert np.abs(ie.turn_on_gyro).max() > 1e-4  # drawn at the configured 2e-3 rad/s: well above that tolerance
    accel_bias = (s.accel - f * (1.0 + ie.scale_accel)).mean(axis=0)
    assert np.allclose(accel_bias, ie.turn_on_accel, atol=4 * ra.std() / np.sqrt(len(ra)) + 2e-3)
    # the config still says datasheet noise, zero delay
    cfg = nominal_config_dict(run)["imu"]
    assert cfg["gyro.noise_density"] == sheet.gyro_noise_density and cfg["delay_s"] == 0.0


def test_axis_tilt_only_when_asked_and_kinematically_exact():
    run = _run(seed=2, variant="random", axis_tilt_deg=0.5, duration=10.0)
    R_hi = run.truth.R_head_imu
    assert _angle_deg(R_hi) == pytest.approx(0.5) and abs(log(R_hi)[2]) < 1e-12  # about a horizontal axis
    t = np.linspace(1.0, 4.0, 50)
    p, R = run.truth.pose(t)
    _, Rb = run.truth.base_pose(t)
    tilt = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", R[:, :, 2], Rb[:, :, 2]), -1, 1)))
    assert np.allclose(tilt, 0.5, atol=1e-9)  # the imu z axis off the rotation axis by the tilt
    kin = run.truth.kinematics(t)
    assert np.allclose(kin.p, p, atol=1e-12) and np.allclose(kin.R, R, atol=1e-12)
    h = 1e-4
    _, R2 = run.truth.pose(t + h)
    omega_num = log(np.einsum("nji,njk->nik", R, R2)) / h
    assert np.abs(omega_num - kin.omega).max() < 5e-4 * np.abs(kin.omega).max()
    # the head's rate shows on the imu's x / y gyros by sin(tilt)
    ratio = np.hypot(kin.omega[:, 0], kin.omega[:, 1]).mean() / np.abs(kin.theta_dot).mean()
    assert ratio == pytest.approx(np.sin(np.radians(0.5)), rel=0.2)
    truth = truth_calibration_dict(run)
    assert truth["extrinsics"]["imu_axis_tilt_deg"] == 0.5 and np.allclose(truth["extrinsics"]["R_head_imu"], R_hi)
    tilted = _run(seed=2, variant="random-tilt", duration=5.0)
    assert 0.1 <= tilted.variation.axis_tilt_deg <= 0.5


@pytest.mark.slow  # fast loop: test_head.py checks the encoder offset of the head model
def test_encoder_zero_offset_in_the_bag_and_the_head_model_recovers_the_base(tmp_path):
    from kls_fusion.geometry.head import HeadModel

    st = SimSettings(platform="car", duration=6.0, seed=3, variant="random-tilt", **SMALL)
    v = draw_variation(st, 6.0)
    assert v.encoder_offset_deg != 0.0 and abs(v.encoder_offset_deg) <= 1.0
    assert _run(seed=3, variant="random", duration=5.0).variation.encoder_offset_deg == 0.0
    assert draw_variation(SimSettings(platform="car", seed=3, variant="random-tilt", encoder_offset_deg=0.25),
                          6.0).encoder_offset_deg == 0.25
    res = simulate(st, tmp_path / "run")
    data = load_sensor_data(res.bag_path, load_config(res.config_path))
    t = (data.frame_angles.t_ns - st.start_time_ns) * 1e-9
    inside = (t > 0.5) & (t < 5.5)
    run = _run(seed=3, variant="random-tilt", duration=6.0)
    theta, _, _ = run.truth.head.angle(t[inside])
    offset = np.radians(v.encoder_offset_deg)
    d = np.angle(np.exp(1j * (data.frame_angles.angle[inside] + offset - theta)))
    assert np.abs(d).max() < 1e-6  # reading = theta - offset
    truth = truth_calibration_dict(run)
    assert truth["extrinsics"]["encoder_offset_deg"] == pytest.approx(v.encoder_offset_deg)
    tilt = log(run.truth.R_head_imu)
    head = HeadModel(tilt=tilt[:2], encoder_offset=offset, l_base_imu=run.calibration.r_axis_imu)
    p, R = run.truth.pose(t[inside])
    pb, Rb = run.truth.base_pose(t[inside])
    R_est, p_est = head.base_from_imu(R, p, data.frame_angles.angle[inside])
    assert np.abs(log(np.einsum("nji,njk->nik", Rb, R_est))).max() < 1e-6
    assert np.abs(p_est - pb).max() < 1e-6


# ----------------------------------------------------------------------------- GNSS


def _innovation_variance(x: np.ndarray, sigma: np.ndarray, tau: float, dt: float) -> float:
    """Variance of x_k - phi x_{k-1} over its AR(1) value (1 - phi^2) sigma^2 (1 for the right tau)."""
    phi = np.exp(-dt / tau)
    e = (x[1:] - phi * x[:-1]) / (np.sqrt(1.0 - phi * phi) * sigma)
    return float(np.mean(e * e))


def test_gauss_markov_gnss_errors_have_the_drawn_correlation_time():
    run = _run(seed=5, variant="random", gnss_model="gauss_markov", duration=None)
    m, ge = run.variation.gnss, run.gnss_errors
    assert m.kind == "gauss_markov" and 30.0 <= m.tau_s <= 300.0 and 0.5 <= m.correlated_fraction <= 0.95
    sig = np.array([m.sigma_h, m.sigma_h, m.sigma_v]) * np.sqrt(m.correlated_fraction)
    dt = 1.0 / run.settings.gnss_rate_hz
    x = ge.correlated
    assert np.allclose(ge.error - x, ge.error - ge.correlated)  # the white remainder is what is left
    assert _innovation_variance(x, sig, m.tau_s, dt) == pytest.approx(1.0, abs=0.06)
    assert abs(_innovation_variance(x, sig, 2 * m.tau_s, dt) - 1.0) > 0.3
    assert abs(_innovation_variance(x, sig, 0.5 * m.tau_s, dt) - 1.0) > 0.3
    # the truth file records the model, readable by the datum evaluation
    truth = truth_calibration_dict(run)
    assert truth["gnss"]["model"] == "gauss_markov" and truth["gnss"]["tau_s"] == pytest.approx(m.tau_s)
    # an explicit correlation time overrides the draw
    assert _run(seed=5, variant="random", gnss_model="gauss_markov", gnss_tau_s=40.0).variation.gnss.tau_s == 40.0


@pytest.mark.parametrize("tau", [30.0, 300.0])
def test_gauss_markov_autocorrelation_at_one_correlation_time(tau):
    model = GnssErrorModel(kind="gauss_markov", sigma_h=0.02, sigma_v=0.04, correlated_fraction=0.8, tau_s=tau)
    t = np.arange(0.0, 400 * tau, 1.0)
    ge = draw_gnss_model_errors(model, 1.0, t, [], [], np.random.default_rng(3))
    e = ge.error[:, :2].ravel(order="F")
    lag = int(tau)
    rho = np.mean(ge.error[lag:, :2] * ge.error[:-lag, :2]) / np.mean(ge.error[:, :2] ** 2)
    assert rho == pytest.approx(0.8 * np.exp(-1.0), abs=0.05)
    assert np.std(e) == pytest.approx(0.02, rel=0.1)
    assert np.allclose(ge.sigma[:, 0].mean(), 0.02, rtol=0.05)  # the receiver reports the fixed sigma


def test_multipath_bursts_and_float_periods():
    run = _run(seed=8, variant="random", gnss_model="mixed", duration=None)
    m, ge = run.variation.gnss, run.gnss_errors
    assert m.bursts and m.floats
    fixed = ~ge.floating
    inside = ge.multipath & fixed & ge.published
    calm = ~ge.multipath & fixed
    assert inside.any()
    # in a burst the error grows much more than the reported sigma; the status stays fixed
    big = np.array([np.abs(ge.error[inside, :2]).max(), np.abs(ge.error[calm, :2]).max()])
    assert big[0] > 2 * big[1] or np.sqrt(np.mean(ge.error[inside, :2] ** 2)) > 1.5 * np.sqrt(np.mean(ge.error[calm, :2] ** 2))
    assert ge.sigma[inside, 0].max() <= 1.5 * 1.15 * m.sigma_h + 1e-12
    # float periods report a larger covariance and carry larger errors
    fl = ge.floating & ge.published
    assert fl.any() and np.array_equal(run.floats, [tuple(f) for f in m.floats if f[0] < run.duration_s])
    assert ge.sigma[fl, 0].min() > 0.085 and ge.sigma[calm, 0].max() < 0.05
    assert np.sqrt(np.mean(ge.error[fl & ~ge.multipath, :2] ** 2)) > 2 * np.sqrt(np.mean(ge.error[calm, :2] ** 2))


def test_float_periods_in_the_bag_and_truth_readable(tmp_path):
    st = SimSettings(platform="automotive", duration=40.0, seed=3, variant="random", gnss_model="float",
                     float_periods=((20.0, 10.0),), reference_cloud=False)
    res = simulate(st, tmp_path / "run")
    cfg = load_config(res.config_path)
    data = load_sensor_data(res.bag_path, cfg)
    t_rel = (data.gnss.t_ns - st.start_time_ns) * 1e-9
    fl = (t_rel >= 20.0) & (t_rel < 30.0)
    sig_h = np.sqrt(data.gnss.cov[:, 0, 0])
    assert np.all(sig_h[fl] > cfg.gnss.fixed.max_sigma_h) and np.all(sig_h[~fl] < cfg.gnss.fixed.max_sigma_h)
    status = res.variation.gnss.float_status
    assert np.all(data.gnss.status[fl] == status) and np.all(data.gnss.status[~fl] == 2)
    g = np.load(res.truth_dir / "gnss.npz")
    assert str(g["model"]) == "float" and np.array_equal(g["floating"], fl)
    frame_err = g["error_enu"]
    assert np.sqrt(np.mean(frame_err[fl, :2] ** 2)) > 2 * np.sqrt(np.mean(frame_err[~fl, :2] ** 2))
    datum = read_gnss_datum(res.truth_dir / "gnss.npz", int(g["t_ns"][0]), int(g["t_ns"][-1]))
    assert datum.n_epochs == int((~fl).sum())


# ----------------------------------------------------------------------------- automotive


def test_automotive_platform(tmp_path):
    st = SimSettings(platform="automotive", duration=30.0, seed=2)
    res = simulate(st, tmp_path / "run")
    with BagReader(res.bag_path) as reader:
        topics = {t: i.count for t, i in reader.topics.items()}
    assert topics == {"/imu/data": 3000, "/gnss/fix": 30}
    cfg = load_config(res.config_path)
    assert cfg.topics.points == "" and cfg.topics.frame_angle == ""
    assert cfg.imu.rate_hz == 100.0 and not cfg.extrinsics.estimate_boresight
    data = load_sensor_data(res.bag_path, cfg)
    sig = np.sqrt(data.gnss.cov[:, 0, 0])
    assert np.all((sig >= 0.05) & (sig <= 0.10)) and np.all(sig < cfg.gnss.fixed.max_sigma_h)
    files = {p.name for p in res.truth_dir.iterdir()}
    assert {"trajectory.tum", "gnss.npz", "calibration.yaml", "biases.npz"} <= files
    assert not files & {"frame_angle.npz", "scene.ply", "reference.laz"}
    assert res.n_pulses == 0 and res.scene is None
    # the full default run lasts 8 minutes and drives over potholes: vertical acceleration bursts ~10 m/s^2
    full = prepare_run(SimSettings(platform="automotive", seed=2), build_mesh=False)
    assert full.duration_s == 480.0 and not full.truth.head.enabled
    holes = [p for p in full.truth.base.potholes if p[0] < full.duration_s - 1]
    assert len(holes) >= 3
    t = np.concatenate([np.arange(p[0] - 0.2, p[0] + 0.8, 0.005) for p in holes])
    f, _ = full.truth.imu_truth(t)
    vertical = np.abs(f[:, 2] - np.median(f[:, 2]))
    assert 4.0 < vertical.max() < 25.0
    quiet, _ = full.truth.imu_truth(np.arange(5.0, 480.0, 0.05))
    assert np.percentile(np.abs(quiet[:, 2] - np.median(quiet[:, 2])), 50) < 0.5
    cal = yaml.safe_load((res.truth_dir / "calibration.yaml").read_text())
    assert cal["platform"] == "automotive" and cal["trajectory"]["potholes"]


def test_cli_variant_flags(tmp_path):
    from kls_fusion.cli import main

    out = tmp_path / "cli"
    rc = main(["simulate", "--platform", "automotive", "--duration", "8", "--seed", "3", "--variant", "random",
               "--noise-factor", "3", "--gnss-model", "multipath", "--gnss-tau", "45", "--out", str(out)])
    assert rc == 0
    cal = yaml.safe_load((out / "truth" / "calibration.yaml").read_text())
    assert cal["variant"]["variant"] == "random" and cal["imu"]["noise_factor"] == 3.0
    assert cal["gnss"]["model"] == "multipath" and cal["gnss"]["tau_s"] == 45.0
    cfg = load_config(out / "config.yaml")
    assert cfg.imu.accel.noise_density == pytest.approx(cal["imu"]["datasheet_accel_noise_density"])
    assert cal["imu"]["allan"]["accel_noise_density"] == pytest.approx(3 * cfg.imu.accel.noise_density)
    rc = main(["simulate", "--platform", "car", "--duration", "1", "--variant", "random", "--noise-factor", "-1",
               "--out", str(tmp_path / "bad")])
    assert rc == 1


# ----------------------------------------------------------------------------- draws and bad input

_PERMS = {tuple(r) for r in scanner_permutations().tolist()}


@hyp_settings(max_examples=40, deadline=None)
@given(seed=hs.integers(0, 2**31 - 1), platform=hs.sampled_from(["car", "bike", "foot", "automotive"]),
       variant=hs.sampled_from(["random", "random-tilt"]))
def test_every_drawn_variation_is_within_its_ranges(seed, platform, variant):
    t_end = 400.0
    v = draw_variation(SimSettings(platform=platform, seed=seed, variant=variant), t_end,
                       automotive=platform == "automotive")
    assert 1.0 <= v.noise_factor <= 30.0 and abs(v.imu_delay_s) <= 0.025 + 1e-12
    assert 0.3 <= v.lever_fraction <= 1.0 and v.scale_sigma_ppm == 1000.0
    assert tuple(v.boresight_nominal_deg.tolist()) in _PERMS
    assert (platform != "automotive") or not np.any(v.boresight_nominal_deg)
    assert (0.1 <= v.axis_tilt_deg <= 0.5) if variant == "random-tilt" else v.axis_tilt_deg == 0.0
    g = v.gnss
    assert 30.0 <= g.tau_s <= 300.0 and 0.0 <= g.correlated_fraction <= 0.95
    lo, hi = (0.05, 0.10) if platform == "automotive" else (0.008, 0.025)
    assert lo <= g.sigma_h <= hi and 1.5 * g.sigma_h <= g.sigma_v <= 2.5 * g.sigma_h
    for events in (g.floats, [b[:2] for b in g.bursts]):
        starts = [s for s, _ in events]
        assert starts == sorted(starts) and all(5.0 <= s < t_end for s in starts)
        assert all(s1 >= s0 + ln0 for (s0, ln0), (s1, _) in itertools.pairwise(events))  # no overlap
    assert all(0.03 <= b[2] <= 0.3 for b in g.bursts) and g.float_status in (1, 2)


@pytest.mark.parametrize("bad", [{"variant": "wild"}, {"variant": "random", "gnss_model": "rtk2"},
                                 {"variant": "random", "noise_factor": 0.0}, {"gnss_tau_s": -5.0, "gnss_model": "white"},
                                 {"axis_tilt_deg": 12.0}, {"boresight_nominal_deg": (0.0, 90.0)},
                                 {"noise_factor": float("nan")}])
def test_bad_variant_settings_name_the_setting(bad):
    with pytest.raises(ConfigError, match="simulate: "):
        prepare_run(SimSettings(platform="car", duration=2.0, seed=1, **bad), build_mesh=False)
