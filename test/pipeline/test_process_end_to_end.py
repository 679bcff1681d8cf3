"""``kls-fusion process`` on a short simulated car run: every output, accuracy against the truth, resume."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import main
from kls_fusion.config import load_config, replace
from kls_fusion.evaluation.trajectory_errors import trajectory_errors
from kls_fusion.io.clouds import read_cloud
from kls_fusion.io.tum import read_tum
from kls_fusion.pipeline.process import process
from kls_fusion.sim.dataset import SimSettings, simulate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "car"
    simulate(SimSettings(platform="car", duration=16.0, seed=3, points_per_second=40_000.0,
                         reference_cloud=False), out)
    return out


@pytest.fixture(scope="module")
def processed(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("run")
    report = process(dataset / "bag", load_config(dataset / "config.yaml"), out, gnss_imu_cloud=True,
                     log=lambda s: None)
    return out, report


def test_outputs_exist_and_are_consistent(processed: tuple[Path, dict]) -> None:
    out, report = processed
    for name in ("trajectory.tum", "calibration.yaml", "cloud.laz", "cloud_gnss_imu.laz", "trajectory.csv",
                 "trajectory.sbet", "trajectory_smrmsg.out", "report.json", "report.html", "config.yaml",
                 "trajectory_bag/metadata.yaml"):
        assert (out / name).exists(), name
    # the geodetic CSV carries the 1-sigma of position and attitude from the posterior samples
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    table = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert header[7:] == ["sigma_e_m", "sigma_n_m", "sigma_u_m", "sigma_roll_deg", "sigma_pitch_deg", "sigma_heading_deg"]
    assert np.all(np.isfinite(table[:, 7:])) and np.all(table[:, 7:] > 0)
    # a 16 s car run: ~1.5 cm horizontal, ~3 cm vertical (the GNSS bias), attitude < 0.1 deg -- also at
    # the ends (the output covers the IMU data, not the spline's prior-held margins)
    assert np.all(table[:, 7:10] < 0.05) and np.all(table[:, 10:] < 0.2)
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["inputs"]["gnss"]["classes"]["fixed"] > 0
    assert report["features"]["n_features"] > 100
    assert report["lidar"]["n_planes"] > 5
    cloud = read_cloud(out / "cloud.laz")
    assert len(cloud) == report["cloud"]["cloud.laz"]["points"] > 10_000
    assert cloud.crs is not None and cloud.crs.origin_lla is not None
    assert cloud.source_id is not None and len(np.unique(cloud.source_id)) > 3  # rotation ids
    # the peak memory after each step: the process's own, non-decreasing, the largest at the end
    mem = report["memory_mb"]
    peaks = [mem["peak_after_step"][s] for s in ("load", "kalman", "gnss_imu", "features", "joint", "cloud")]
    assert 0 < peaks[0] and np.all(np.diff(peaks) >= 0) and mem["peak"] >= peaks[-1]


def test_trajectory_accuracy_against_truth(processed: tuple[Path, dict], dataset: Path) -> None:
    out, _ = processed
    truth = read_tum(dataset / "truth" / "trajectory.tum")
    final = trajectory_errors(read_tum(out / "trajectory.tum"), truth).summary()
    kalman = trajectory_errors(read_tum(out / "kalman" / "trajectory.tum"), truth).summary()
    # a 16 s run inherits the GNSS's slowly varying error (a few cm): bound it loosely, but the
    # attitude must be far better than the Kalman filter's with the rotating head
    assert final["position_3d"]["rmse"] < 0.10
    assert final["roll_deg"]["rmse"] < 0.03 and final["pitch_deg"]["rmse"] < 0.03
    assert final["heading_deg"]["rmse"] < 0.1
    assert final["heading_deg"]["rmse"] < 0.5 * kalman["heading_deg"]["rmse"]


def test_base_link_trajectory_matches_the_platform_truth(processed: tuple[Path, dict], dataset: Path,
                                                          tmp_path: Path) -> None:
    out, _ = processed
    run = tmp_path / "run"
    shutil.copytree(out, run)
    cfg = replace(load_config(dataset / "config.yaml"), frame={"trajectory_frame": "base_link"})
    again = process(dataset / "bag", cfg, run, resume=True, until="joint", log=lambda s: None)
    assert again["reused_steps"] == ["kalman", "gnss_imu", "features", "joint"]  # an output setting
    base = trajectory_errors(read_tum(run / "trajectory.tum"), read_tum(dataset / "truth" / "base_trajectory.tum"))
    imu = trajectory_errors(read_tum(out / "trajectory.tum"), read_tum(dataset / "truth" / "trajectory.tum"))
    b, i = base.summary(), imu.summary()
    # the platform's errors are the imu's (the head model adds the encoder's, far below them)
    assert b["position_3d"]["rmse"] < 0.10 and abs(b["position_3d"]["rmse"] - i["position_3d"]["rmse"]) < 0.005
    for angle in ("roll_deg", "pitch_deg", "heading_deg"):
        assert b[angle]["rmse"] < i[angle]["rmse"] + 0.02, angle


def test_resume_reuses_every_step(processed: tuple[Path, dict], dataset: Path) -> None:
    out, _ = processed
    again = process(dataset / "bag", load_config(dataset / "config.yaml"), out, resume=True, until="joint",
                    log=lambda s: None)
    assert again["reused_steps"] == ["kalman", "gnss_imu", "features", "joint"]


def test_missing_topic_is_a_clear_error(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text((dataset / "config.yaml").read_text().replace("/imu/data", "/imu/missing"))
    rc = main(["process", str(dataset / "bag"), "--config", str(cfg), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "/imu/missing" in err and "Traceback" not in err


def test_outer_iteration_repeats_steps_4_to_6(processed: tuple[Path, dict], dataset: Path, tmp_path: Path) -> None:
    out, _ = processed
    import shutil

    from kls_fusion.config import replace

    work = tmp_path / "outer"
    shutil.copytree(out, work)
    cfg = replace(load_config(dataset / "config.yaml"), solver={"outer_iterations": 2})
    rep = process(dataset / "bag", cfg, work, resume=True, until="joint", log=lambda s: None)
    # the solver section changed, so step 3 on is recomputed; steps 4-6 run twice
    assert "features.2" in rep and "joint.2" in rep
    assert (work / "joint.2" / "done.json").exists()
    assert rep["features.2"]["n_features"] > 100


def test_truth_evaluation_compares_step_6_with_step_3(processed: tuple[Path, dict], dataset: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    out = tmp_path / "o"
    shutil.copytree(processed[0], out)
    truth = dataset / "truth"
    rc = main(["process", str(dataset / "bag"), "--config", str(dataset / "config.yaml"), "--out", str(out),
               "--resume", "--gnss-imu-cloud", "--reference", str(truth / "scene.ply"), "--truth", str(truth)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Step 6 (GNSS/IMU/LiDAR) against step 3 (GNSS/IMU) of the same run" in text and "GNSS datum" in text
    ev = json.loads((out / "report.json").read_text())["evaluation"]
    rows = {r["figure"]: r for r in ev["step_comparison"]}
    assert {"position 3D RMSE", "heading RMSE", "position 3D about the GNSS datum", "true surface, planar, RMSE 5/95",
            "precision SD 5/95 (Table 2)"} <= set(rows)
    # the figures are the evaluations' own, the ratio final / step 3
    tt = read_tum(truth / "trajectory.tum")
    for name, tum in (("final", out / "trajectory.tum"), ("step3", out / "gnss_imu" / "trajectory.tum")):
        rmse = trajectory_errors(read_tum(tum), tt).summary()["position_3d"]["rmse"]
        assert rows["position 3D RMSE"][name] == pytest.approx(1e3 * rmse)
    for r in rows.values():
        assert r["ratio"] == pytest.approx(r["final"] / r["step3"]) and r["better"] == (r["final"] < r["step3"])
    assert rows["heading RMSE"]["better"]  # the planes fix the heading even on 16 s
    assert ev["step3"]["mesh"]["planar_stats"] and (out / "evaluation_gnss_imu" / "evaluation.json").exists()
    mem = json.loads((out / "report.json").read_text())["memory_mb"]
    assert 0 < mem["before_evaluation"] <= mem["peak_with_evaluation"]
