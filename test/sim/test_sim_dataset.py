"""Simulated datasets: bag content, georeferencing against the scene, truth files, determinism."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from kls_fusion.config import load_config
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.geometry.so3 import log, quat_slerp, quat_to_matrix
from kls_fusion.io.bags import BagReader
from kls_fusion.io.sensor_data import iter_scans, load_sensor_data
from kls_fusion.io.tum import read_tum
from kls_fusion.sim.dataset import SimSettings, cached_scene, imu_samples, prepare_run, simulate, write_reference_cloud
from kls_fusion.sim.scene import RayCaster, build_scene, point_plane_distance
from kls_fusion.sim.trajectory import wrap_angle

SEED = 4
SMALL = dict(points_per_second=30_000.0, reference_cloud=False, write_scene=False)


@pytest.fixture(scope="module")
def scene():
    return cached_scene(SEED)


@pytest.fixture(scope="module")
def car(tmp_path_factory, scene):
    """6 s of car data starting in motion (static start 1 s), per-point truth saved."""
    st = SimSettings(platform="car", duration=6.0, seed=SEED, static_start_s=1.0, save_point_truth=True,
                     points_per_second=40_000.0, reference_cloud=False, write_scene=True)
    return simulate(st, tmp_path_factory.mktemp("car") / "run", scene=scene)


def _georeference(res, scan_t_ns, xyz_scanner, cal=None, pose=None):
    cal = cal or res.calibration
    t = (scan_t_ns - res.settings.start_time_ns) * 1e-9
    p, R = pose(t) if pose is not None else res.truth.pose(t)
    x_imu = xyz_scanner @ cal.M_scanner.T + cal.l_scanner
    return p + np.einsum("nij,nj->ni", R, x_imu), p + R @ cal.l_scanner


def _scans(res):
    cfg = load_config(res.config_path)
    scans = list(iter_scans(res.bag_path, cfg))
    t = np.concatenate([s.t_ns for s in scans])
    xyz = np.concatenate([s.xyz for s in scans])
    return scans, t, xyz


# ----------------------------------------------------------------------------- bag


def test_bag_opens_with_rosbags_and_has_expected_topics_counts_rates(car):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([car.bag_path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == {
            "/imu/data": "sensor_msgs/msg/Imu",
            "/gnss/fix": "sensor_msgs/msg/NavSatFix",
            "/scanner/frame_angle": "sensor_msgs/msg/JointState",
            "/scanner/points": "sensor_msgs/msg/PointCloud2",
        }
        assert conns["/imu/data"].msgcount == 6 * 400
        assert conns["/scanner/frame_angle"].msgcount == 6 * 100
        assert conns["/gnss/fix"].msgcount == 42  # 7 Hz, no outage in the first 6 s
        assert conns["/scanner/points"].msgcount == 6 * 20
        stamps: dict[str, list[int]] = {}
        last_log = 0
        for c, t_log, raw in reader.messages():
            assert t_log >= last_log  # log-time order
            last_log = t_log
            msg = reader.deserialize(raw, c.msgtype)
            stamps.setdefault(c.topic, []).append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            if c.topic == "/scanner/frame_angle":
                assert list(msg.name) == ["frame"] and len(msg.position) == 1 and len(msg.velocity) == 1
                assert -np.pi <= msg.position[0] < np.pi and abs(msg.velocity[0]) <= np.radians(150) + 1e-9
            elif c.topic == "/gnss/fix":
                assert msg.status.status == 2 and msg.position_covariance_type == 2
                cov = np.asarray(msg.position_covariance).reshape(3, 3)
                assert 0.01 < np.sqrt(cov[0, 0]) < 0.02 and 0.02 < np.sqrt(cov[2, 2]) < 0.04
            elif c.topic == "/scanner/points":
                assert msg.header.frame_id == "scanner"
                assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "time"]
            elif c.topic == "/imu/data":
                assert msg.header.frame_id == "imu" and msg.orientation_covariance[0] == -1.0
    for topic, rate in (("/imu/data", 400), ("/gnss/fix", 7), ("/scanner/frame_angle", 100), ("/scanner/points", 20)):
        dt = np.diff(np.array(stamps[topic])) * 1e-9
        assert np.median(dt) == pytest.approx(1.0 / rate, abs=1e-9), topic
        assert np.all(dt > 0), topic
    start = car.settings.start_time_ns
    assert stamps["/imu/data"][0] == start + 3_000_000  # physical t = 0 plus the 3 ms delay
    assert stamps["/scanner/frame_angle"][0] == start


def test_bag_content_matches_the_truth(car):
    """IMU messages are the simulator's IMU; encoder = wrapped true head angle; GNSS = true
    antenna position (lever arm l_g in imu axes) + the recorded error."""
    cfg = load_config(car.config_path)
    data = load_sensor_data(car.bag_path, cfg)
    run = prepare_run(car.settings, car.scene)
    ref = imu_samples(run, 0.0, 6.0 + 0.01)
    assert np.array_equal(data.imu.t_ns, ref.t_ns)
    assert np.array_equal(data.imu.gyro, ref.gyro) and np.array_equal(data.imu.accel, ref.accel)
    fa = data.frame_angles
    th, rate, _ = car.truth.head.angle((fa.t_ns - car.settings.start_time_ns) * 1e-9)
    assert np.allclose(fa.angle, wrap_angle(th), atol=1e-12)
    g = np.load(car.truth_dir / "gnss.npz")
    assert np.array_equal(g["t_ns"], data.gnss.t_ns)
    enu = LocalFrame(car.settings.site_origin_lla).lla_to_enu(data.gnss.lla)
    assert np.allclose(enu - g["antenna_enu"], g["error_enu"], atol=2e-6)
    p, R = car.truth.pose((data.gnss.t_ns - car.settings.start_time_ns) * 1e-9)
    assert np.allclose(g["antenna_enu"], p + R @ car.calibration.l_gnss, atol=1e-9)
    # the antenna circles the rotation axis: 10-20 cm horizontally
    r_h = np.linalg.norm((car.calibration.r_axis_imu + car.calibration.l_gnss)[:2])
    assert 0.10 < r_h < 0.20
    assert np.allclose(np.sqrt(data.gnss.cov[:, 0, 0]), g["sigma"][:, 0])


def test_points_georeference_onto_the_scene_surfaces(car):
    """Points georeferenced with the true trajectory and calibration lie on their hit
    triangles with RMSE ~ range noise; nominal calibration or a 200 Hz slerp is worse/similar."""
    _, t, xyz = _scans(car)
    pt = np.load(car.truth_dir / "points.npz")
    assert np.array_equal(pt["t_ns"], t)  # every point its own time, in order
    assert np.unique(t).size == t.size
    x_map, o_map = _georeference(car, t, xyz)
    d = point_plane_distance(car.scene, x_map, pt["triangle"])
    rmse = np.sqrt(np.mean(d**2))
    sigma = car.settings.range_noise
    assert 0.3 * sigma < rmse < 1.05 * sigma
    assert np.max(np.abs(d)) < 6 * sigma
    # along the ray the residual is exactly the range noise
    along = np.linalg.norm(x_map - o_map, axis=1) - pt["range_true"]
    assert np.std(along) == pytest.approx(sigma, rel=0.05) and abs(np.mean(along)) < 3 * sigma / np.sqrt(t.size)
    # casting again from the scanner towards the point finds the same surface at the same range
    caster = RayCaster(car.scene)
    sub = slice(None, None, 50)
    u = (x_map - o_map)[sub]
    r_meas = np.linalg.norm(u, axis=1)
    hits = caster.cast(o_map[sub], u / r_meas[:, None], 200.0)
    assert np.mean(np.abs(hits.range - r_meas) < 5 * sigma) > 0.99
    # the nominal calibration (mm / 0.0x deg off) moves points measurably off the surfaces
    x_nom, _ = _georeference(car, t, xyz, cal=car.nominal)
    rmse_nom = np.sqrt(np.mean(point_plane_distance(car.scene, x_nom, pt["triangle"]) ** 2))
    assert rmse_nom > 1.2 * rmse
    # slerp / linear interpolation of the 200 Hz truth file is nearly as good as the model
    tum = read_tum(car.truth_dir / "trajectory.tum")
    i = np.clip(np.searchsorted(tum.t_ns, t) - 1, 0, len(tum) - 2)
    s = (t - tum.t_ns[i]) / (tum.t_ns[i + 1] - tum.t_ns[i])

    def interp(tt):
        q = quat_slerp(tum.q[i], tum.q[i + 1], s)
        return tum.p[i] + s[:, None] * (tum.p[i + 1] - tum.p[i]), quat_to_matrix(q)

    x_tum, _ = _georeference(car, t, xyz, pose=interp)
    rmse_tum = np.sqrt(np.mean(point_plane_distance(car.scene, x_tum, pt["triangle"]) ** 2))
    assert rmse_tum < 1.2 * rmse
    # realistic returns: most pulses hit something, points cover near and far ranges and many classes
    assert 0.4 < car.n_points / car.n_pulses < 0.9
    r = np.linalg.norm(xyz, axis=1)
    assert r.min() >= 1.0 and r.max() <= 150.0 and np.percentile(r, 90) > 15.0
    cls = car.scene.class_id[pt["triangle"]]
    assert {1, 2, 3, 4, 5, 6, 11}.issubset(set(np.unique(cls).tolist()))


def test_truth_files(car):
    tum = read_tum(car.truth_dir / "trajectory.tum")
    dt = np.diff(tum.t_ns)
    assert np.all(dt == 5_000_000) and tum.t_ns[0] == car.settings.start_time_ns
    p, R = car.truth.pose((tum.t_ns - car.settings.start_time_ns) * 1e-9)
    assert np.abs(tum.p - p).max() < 2e-6
    assert np.abs(log(np.einsum("nji,njk->nik", R, quat_to_matrix(tum.q)))).max() < 1e-8
    cal = yaml.safe_load((car.truth_dir / "calibration.yaml").read_text())
    assert np.allclose(cal["extrinsics"]["l_gnss"], car.calibration.l_gnss)
    assert np.allclose(cal["extrinsics"]["M_scanner"], car.calibration.M_scanner)
    assert cal["imu"]["delay_s"] == pytest.approx(0.003)
    assert all(300 <= abs(v) <= 800 for v in cal["imu"]["gyro_scale_ppm"] + cal["imu"]["accel_scale_ppm"])
    b = np.load(car.truth_dir / "biases.npz")
    bg, _ = car.imu_errors.bias_at((b["t_ns"] - car.settings.start_time_ns) * 1e-9)
    assert np.allclose(b["gyro_bias"], bg)
    fa = np.load(car.truth_dir / "frame_angle.npz")
    assert fa["t_ns"].size == 600
    from kls_fusion.io.clouds import read_mesh

    mesh = read_mesh(car.truth_dir / "scene.ply")
    assert np.array_equal(mesh.vertices, car.scene.vertices) and np.array_equal(mesh.planar, car.scene.planar)
    labels = np.load(car.truth_dir / "scene_labels.npz")
    assert np.array_equal(labels["class_id"], car.scene.class_id)


def test_config_is_nominal_and_loads(car):
    cfg = load_config(car.config_path)
    off_g = np.abs(np.array(cfg.extrinsics.l_gnss) - car.calibration.l_gnss)
    off_s = np.abs(np.array(cfg.extrinsics.l_scanner) - car.calibration.l_scanner)
    assert np.all((off_g >= 0.003 - 1e-12) & (off_g <= 0.008)) and np.all((off_s >= 0.003 - 1e-12) & (off_s <= 0.008))
    assert cfg.extrinsics.boresight_rpy_deg == [0.0, 0.0, 0.0]
    assert np.all((np.abs(car.calibration.boresight_rpy_deg) >= 0.01) & (np.abs(car.calibration.boresight_rpy_deg) <= 0.05))
    assert cfg.imu.delay_s == 0.0 and cfg.imu.rate_hz == 400.0
    assert cfg.imu.gyro.noise_density == pytest.approx(np.radians(0.2) / 60)  # 0.2 deg/sqrt(h)
    assert cfg.imu.accel.noise_density == pytest.approx(0.05 / 60)  # 0.05 m/s/sqrt(h)
    assert cfg.frame.origin_lla == [48.1, 11.6, 520.0]
    assert cfg.lidar.point_time.convention == "relative_s"


@pytest.mark.parametrize("convention", ["relative_ns", "absolute_s"])
def test_time_conventions_round_trip(tmp_path, scene, convention):
    st = SimSettings(platform="bike", duration=1.0, seed=SEED, time_convention=convention, save_point_truth=True,
                     **SMALL)
    res = simulate(st, tmp_path / "run", scene=scene)
    scans, t, _ = _scans(res)
    assert scans[0].time_source == convention
    pt = np.load(res.truth_dir / "points.npz")
    tol = 0 if convention == "relative_ns" else 1000  # absolute float64 seconds: ~0.24 us
    assert t.size == pt["t_ns"].size and np.max(np.abs(t - pt["t_ns"])) <= tol


def test_options_rates_no_encoder_no_rotation_outage(tmp_path, scene):
    st = SimSettings(platform="foot", duration=4.0, seed=SEED, imu_rate_hz=100.0, gnss_rate_hz=1.0,
                     include_encoder_topic=False, head_rotation=False, outages=((1.5, 1.0),),
                     float_periods=((3.0, 1.0),), float_status=1, imu_noise=False, **SMALL)
    res = simulate(st, tmp_path / "run", scene=scene)
    with BagReader(res.bag_path) as reader:
        topics = reader.topics
    assert set(topics) == {"/imu/data", "/gnss/fix", "/scanner/points"}
    assert topics["/imu/data"].count == 400
    cfg = load_config(res.config_path)
    data = load_sensor_data(res.bag_path, cfg)
    # epochs at 0, 1, 2, 3 s; the one at 2 s falls into the outage; the one at 3 s is float (status 1)
    t_rel = (data.gnss.t_ns - st.start_time_ns) * 1e-9
    assert np.allclose(t_rel, [0.0, 1.0, 3.0])
    assert data.gnss.status.tolist() == [2, 2, 1]
    assert np.sqrt(data.gnss.cov[2, 0, 0]) > 0.15
    assert data.frame_angles is None
    # the head does not turn: at rest the gyro reads only the Earth rate
    assert np.all(np.abs(data.imu.gyro[:50]) < 1e-4)
    assert cfg.imu.rate_hz == 100.0


def test_reference_cloud_from_static_stations(tmp_path, scene):
    st = SimSettings(platform="car", duration=2.0, seed=SEED, reference_step_deg=1.0, reference_cloud=True,
                     points_per_second=20_000.0, write_scene=False)
    run = prepare_run(st, scene)
    from kls_fusion.io.clouds import read_cloud
    from kls_fusion.sim.dataset import reference_stations

    stations = reference_stations(run)
    assert stations.shape == (1, 3)  # the car has not left its first 40 m yet
    caster = RayCaster(scene)
    n = write_reference_cloud(run, caster, tmp_path / "reference.laz")
    cloud = read_cloud(tmp_path / "reference.laz")
    assert len(cloud) == n and n > 10_000
    assert cloud.crs is not None and cloud.crs.origin_lla == st.site_origin_lla
    u = cloud.xyz - stations[0]
    r = np.linalg.norm(u, axis=1)
    assert r.max() <= st.reference_max_range + 0.01
    hits = caster.cast(np.broadcast_to(stations[0], u.shape), u / r[:, None], 100.0)
    res = r - hits.range
    # 0.1 mm LAS quantization can move a ray off a leaf edge: robust statistics
    assert 1.4826 * np.median(np.abs(res)) == pytest.approx(st.reference_noise, rel=0.1)
    assert np.mean(np.abs(res) < 5 * st.reference_noise) > 0.99


def test_determinism_and_prefix(tmp_path, scene):
    def raw(path):
        out: dict[str, list[bytes]] = {}
        with BagReader(path) as reader:
            for topic, t_log, data, _ in reader.raw_messages(list(reader.topics)):
                out.setdefault(topic, []).append((t_log, bytes(data)))
        return out

    st = SimSettings(platform="bike", duration=2.0, seed=SEED, **SMALL)
    a = simulate(st, tmp_path / "a", scene=build_scene(SEED))  # scene rebuilt from the seed
    b = simulate(st, tmp_path / "b", scene=scene)
    ra, rb = raw(a.bag_path), raw(b.bag_path)
    assert ra == rb
    for name in ("trajectory.tum", "calibration.yaml", "gnss.npz"):
        assert (a.truth_dir / name).read_bytes() == (b.truth_dir / name).read_bytes()
    # a shorter run is an exact prefix of a longer one
    short = simulate(SimSettings(platform="bike", duration=1.0, seed=SEED, **SMALL), tmp_path / "c", scene=scene)
    rs = raw(short.bag_path)
    for topic, msgs in rs.items():
        longer = [m for m in ra[topic] if m[0] <= msgs[-1][0]]
        assert msgs == longer[: len(msgs)], topic
    # another seed changes the data
    other = simulate(SimSettings(platform="bike", duration=1.0, seed=SEED + 1, scene_seed=SEED, **SMALL),
                     tmp_path / "d", scene=scene)
    assert raw(other.bag_path)["/imu/data"] != rs["/imu/data"]


def test_cli_simulate(tmp_path):
    from kls_fusion.cli import main

    out = tmp_path / "cli"
    rc = main(["simulate", "--platform", "foot", "--duration", "1.5", "--seed", str(SEED), "--points-per-second", "20000",
               "--imu-delay", "0.005", "--outage", "0.5", "0.5", "--time-convention", "relative_ns", "--out", str(out)])
    assert rc == 0
    cal = yaml.safe_load((out / "truth" / "calibration.yaml").read_text())
    assert cal["imu"]["delay_s"] == pytest.approx(0.005)
    assert cal["gnss"]["outages"] == [[0.5, 0.5]]
    assert (out / "truth" / "reference.laz").is_file() and (out / "truth" / "scene.ply").is_file()
    assert load_config(out / "config.yaml").lidar.point_time.convention == "relative_ns"
    assert main(["simulate", "--platform", "foot", "--duration", "1", "--out", str(out)]) == 1  # bag exists


def test_sim_imports_no_ros():
    code = ("import sys; sys.modules['rclpy'] = None; "
            "import kls_fusion.sim.dataset, kls_fusion.sim.scene, kls_fusion.sim.platforms, kls_fusion.sim.sensors")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


def test_noise_switches_leave_the_truth_and_the_reported_covariance() -> None:
    quiet = prepare_run(SimSettings(platform="car", duration=20.0, seed=2, gnss_noise=False, imu_noise=False),
                        build_mesh=False)
    noisy = prepare_run(SimSettings(platform="car", duration=20.0, seed=2), build_mesh=False)
    assert np.all(quiet.gnss_errors.error == 0.0) and np.any(noisy.gnss_errors.error != 0.0)
    assert np.array_equal(quiet.gnss_errors.sigma, noisy.gnss_errors.sigma)  # what the receiver reports
    assert np.array_equal(quiet.gnss_errors.floating, noisy.gnss_errors.floating)
    assert np.all(quiet.imu_errors.scale_gyro == 0.0) and quiet.imu_errors.delay_s == noisy.imu_errors.delay_s
