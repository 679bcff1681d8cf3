"""``kls-fusion process`` and ``export`` on a short simulated run: every deliverable read back with an
independent reader (laspy, pyproj, numpy) for CRS, heights, times and fields."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from pyproj import CRS, Transformer

from kls_fusion.cli import main
from kls_fusion.config import load_config
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.pipeline.process import process
from kls_fusion.sim.dataset import SimSettings, simulate

pytestmark = pytest.mark.slow
GPS_EPOCH_UNIX = 315_964_800


def _with_crs(cfg, value):  # type: ignore[no-untyped-def]
    return dataclasses.replace(cfg, frame=dataclasses.replace(cfg.frame, output_crs=value))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, Path]:
    data = tmp_path_factory.mktemp("sim") / "car"
    simulate(SimSettings(platform="car", duration=16.0, seed=3, points_per_second=20_000.0,
                         reference_cloud=False), data)
    out = tmp_path_factory.mktemp("run")
    cfg = _with_crs(load_config(data / "config.yaml"), "EPSG:25832")
    report = process(data / "bag", cfg, out, log=lambda s: None)
    return out, report, data


def _origin(out: Path) -> LocalFrame:
    return LocalFrame(json.loads((out / "report.json").read_text())["inputs"]["map_origin_lla"])


def test_cloud_crs_heights_and_fields(run: tuple[Path, dict, Path]) -> None:
    out, report, _ = run
    las = laspy.read(out / "cloud.laz")
    crs = las.header.parse_crs()
    assert crs.is_projected and len(crs.axis_info) == 3 and crs.axis_info[2].name == "Ellipsoidal height"
    assert crs.to_2d() == CRS.from_epsg(25832)
    n = las.header.point_count
    assert n == report["cloud"]["cloud.laz"]["points"] > 10_000
    assert las.header.number_of_points_by_return[0] == n and np.all(np.asarray(las.return_number) == 1)
    assert np.all(np.asarray(las.number_of_returns) == 1) and np.all(np.asarray(las.classification) == 0)
    angle = np.asarray(las.scan_angle) * 0.006
    assert angle.std() > 20.0 and np.abs(angle).max() <= 180.0  # a mirror sweep, not a constant
    refl = np.asarray(las.reflectance)
    assert refl.dtype == np.float32 and refl.max() > 100.0  # the simulator's intensities, unscaled
    # heights: back through pyproj alone (3-D UTM -> geodetic 3-D -> ECEF -> map ENU)
    lon, lat, h = Transformer.from_crs(crs, "EPSG:4979", always_xy=True).transform(las.x, las.y, las.z)
    frame = _origin(out)
    enu = frame.lla_to_enu(np.column_stack([lat, lon, h]))
    traj = np.loadtxt(out / "trajectory.tum")
    assert abs(np.median(enu[:, 2]) - np.median(traj[:, 3])) < 10.0  # the street around the car, not 47 m off
    coords = report["cloud"]["cloud.laz"]["coordinates"]
    assert coords["height"] == "ellipsoidal height" and coords["crs"] == "EPSG:25832"


def test_times_share_one_base(run: tuple[Path, dict, Path]) -> None:
    out, _, _ = run
    info = json.loads((out / "trajectory_sbet.json").read_text())
    sbet = np.fromfile(out / "trajectory.sbet", dtype="<f8").reshape(-1, 17)
    gps_sbet = info["gps_week"] * 604_800 + sbet[:, 0]
    tum_t = np.loadtxt(out / "trajectory.tum")[:, 0]
    assert np.abs(gps_sbet - (tum_t - GPS_EPOCH_UNIX + info["gps_minus_utc_s"])).max() < 1e-5
    csv = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert np.abs(csv[:, 0] - gps_sbet).max() < 1e-5
    las = laspy.read(out / "cloud.laz")
    gps_las = np.asarray(las.gps_time) + 1e9
    # the cloud covers the adjusted trajectory, the SBET the IMU data within it (margins of a few samples)
    assert abs(gps_las.min() - gps_sbet[0]) < 0.1 and abs(gps_las.max() - gps_sbet[-1]) < 0.1


def test_sbet_accelerations_and_rates_agree_with_its_velocities(run: tuple[Path, dict, Path]) -> None:
    out, _, _ = run
    sbet = np.fromfile(out / "trajectory.sbet", dtype="<f8").reshape(-1, 17)
    t = sbet[:, 0]
    a_ned = np.gradient(sbet[:, 4:7], t, axis=0)
    r, p, y = sbet[:, 7], sbet[:, 8], sbet[:, 9]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R_ned_body = np.stack([np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
                           np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
                           np.stack([-sp, cp * sr, cp * cr], -1)], axis=1)
    a_body = np.einsum("nji,nj->ni", R_ned_body, a_ned)
    inner = slice(20, -20)
    assert np.abs(sbet[inner, 11:14]).max() > 0.1  # not all zero
    err = sbet[inner, 11:14] - a_body[inner]
    assert np.sqrt(np.mean(err**2)) < 0.05
    heading_rate = np.gradient(np.unwrap(y), t)
    assert np.sqrt(np.mean((sbet[inner, 16] - heading_rate[inner] * cp[inner] * cr[inner]) ** 2)) < 0.05


def test_smrmsg_sigmas_are_the_adjustments(run: tuple[Path, dict, Path]) -> None:
    out, report, _ = run
    rms = np.fromfile(out / "trajectory_smrmsg.out", dtype="<f8").reshape(-1, 10)
    sbet = np.fromfile(out / "trajectory.sbet", dtype="<f8").reshape(-1, 17)
    assert np.array_equal(rms[:, 0], sbet[:, 0])
    cal = report["joint"]["calibration"]
    assert len(cal["pose_sigma_times_s"]) == len(cal["position_sigma_m"])
    sig = np.asarray(cal["position_sigma_m"])  # E, N, U
    t_ref = np.loadtxt(out / "trajectory.tum")[0, 0]
    info = json.loads((out / "trajectory_sbet.json").read_text())
    tum0_gps = t_ref - GPS_EPOCH_UNIX + info["gps_minus_utc_s"] - info["gps_week"] * 604_800
    # the sigma grid is relative to the adjustment's epoch: the medians over the run are compared
    for k_smrmsg, k_enu in ((1, 1), (2, 0), (3, 2)):
        ratio = np.median(rms[:, k_smrmsg]) / np.median(sig[:, k_enu])
        assert 0.8 < ratio < 1.25
    assert tum0_gps == pytest.approx(sbet[0, 0], abs=1e-5)


def test_process_log_and_report(run: tuple[Path, dict, Path]) -> None:
    out, _, _ = run
    log = (out / "process.log").read_text()
    for line in ("INFO  [kalman] running", "INFO  [cloud] writing", "kls-fusion process summary", "DEBUG libraries:",
                 "DEBUG PROJ ", "DEBUG effective configuration:", "DEBUG report quality:"):
        assert line in log, line
    page = (out / "report.html").read_text()
    for text in ("Trajectory 1-sigma over time", "Separation step 3 - step 6", "GNSS fix status and residuals",
                 "Calibration against its prior", "ppm", "Output coordinates", "ellipsoidal height", "commit",
                 "class='verdict q-"):
        assert text in page, text
    report = json.loads((out / "report.json").read_text())
    rows = report["calibration_vs_prior"]
    delay = next(r for r in rows if r["parameter"] == "imu_delay")
    assert delay["unit"] == "ms" and delay["observable"] and abs(delay["estimate"] - 3.0) < 1.0  # simulated 3 ms
    assert all(isinstance(r["observable"], bool) for r in rows)  # each row says whether the data observed it


def test_export_to_another_crs_and_format_without_reprocessing(run: tuple[Path, dict, Path], tmp_path: Path) -> None:
    out, _, _ = run
    src = laspy.read(out / "cloud.laz")
    assert main(["export", str(out), "--crs", "EPSG:32632", "--format", "las", "--dest", str(tmp_path / "utm")]) == 0
    dst = laspy.read(tmp_path / "utm" / "cloud.las")
    t = Transformer.from_crs(CRS.from_epsg(25832).to_3d(), CRS.from_epsg(32632).to_3d(), always_xy=True)
    x, y, z = t.transform(src.x, src.y, src.z)
    assert np.abs(np.asarray(dst.x) - x).max() < 0.01 and np.abs(np.asarray(dst.z) - z).max() < 0.01
    assert dst.header.parse_crs().to_2d() == CRS.from_epsg(32632)
    for name in ("gps_time", "intensity", "scan_angle", "return_number", "rotation_id", "reflectance"):
        assert np.array_equal(np.asarray(src[name]), np.asarray(dst[name])), name
    traj = np.loadtxt(tmp_path / "utm" / "trajectory.csv", delimiter=",", skiprows=2)
    assert traj.shape[1] == 7 and 600_000 < np.median(traj[:, 1]) < 800_000
    try:
        import copclib  # noqa: F401
    except ImportError:
        pass
    else:
        assert main(["export", str(out), "--crs", "25832", "--format", "copc", "--dest", str(tmp_path / "copc")]) == 0
        with laspy.CopcReader.open(tmp_path / "copc" / "cloud.copc.laz") as reader:
            assert len(reader.query()) == len(src.points)
    # a grid this machine lacks: refused, nothing written
    code = main(["export", str(out), "--crs", "EPSG:25832+7837", "--dest", str(tmp_path / "dhhn")])
    from pyproj.transformer import TransformerGroup

    if not TransformerGroup("EPSG:4979", "EPSG:25832+7837").best_available:
        assert code == 1 and not (tmp_path / "dhhn").exists()


def test_changing_the_output_crs_reuses_every_step(run: tuple[Path, dict, Path]) -> None:
    out, _, data = run
    cfg = _with_crs(load_config(data / "config.yaml"), 0)
    again = process(data / "bag", cfg, out, resume=True, log=lambda s: None)
    assert again["reused_steps"] == ["kalman", "gnss_imu", "features", "joint"]
    las = laspy.read(out / "cloud.laz")
    assert las.header.vlrs.get("WktCoordinateSystemVlr")[0].string.startswith("LOCAL_CS[")
