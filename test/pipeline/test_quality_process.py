"""``kls-fusion process`` quality control end to end on a short simulated car run (steps 2-3):
a good run passes with its quality section, broken configurations and data end with exit code 3
after writing every output (``--accept-quality``: 0), the GNSS hold-out agrees with the truth,
and GNSS/IMU-only runs are first-class."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import main
from kls_fusion.config import dump_config, load_config, replace
from kls_fusion.errors import EXIT_ERROR, EXIT_OK, EXIT_QUALITY
from kls_fusion.io.bags import BagReader, BagWriter
from kls_fusion.sim.dataset import SimSettings, simulate

TRAJECTORY_OUTPUTS = ("trajectory.tum", "calibration.yaml", "trajectory.csv", "trajectory.sbet",
                      "trajectory_smrmsg.out", "trajectory_bag/metadata.yaml", "report.json", "report.html")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "car"
    simulate(SimSettings(platform="car", duration=12.0, seed=1, points_per_second=20_000.0, reference_cloud=False), out)
    return out


def _process(bag: Path, cfg: Path, out: Path, *extra: str) -> tuple[int, dict]:
    rc = main(["process", str(bag), "--config", str(cfg), "--out", str(out), "--until", "gnss_imu", *extra])
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    return rc, report


def _statuses(report: dict) -> dict[str, str]:
    return {c["check"]: c["status"] for c in report["quality"]["checks"]}


def _variant(dataset: Path, tmp: Path, name: str, **sections: dict) -> Path:
    path = tmp / f"{name}.yaml"
    dump_config(replace(load_config(dataset / "config.yaml"), **sections), path)
    return path


@pytest.fixture(scope="module")
def good(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, Path]:
    out = tmp_path_factory.mktemp("good")
    rc, report = _process(dataset / "bag", dataset / "config.yaml", out, "--holdout-gnss", "5")
    return rc, report, out


def test_a_good_run_passes_with_a_quality_section(good: tuple[int, dict, Path]) -> None:
    rc, report, out = good
    assert rc == EXIT_OK
    quality = report["quality"]
    assert quality["status"] in ("pass", "warn") and quality["counts"]["fail"] == 0
    checks = _statuses(report)
    for name in ("kalman.gnss_agreement", "gnss_imu.convergence", "gnss_imu.residuals.gnss_fixed", "gnss_imu.prior.l_gnss.x",
                 "gnss_imu.prior.imu_delay", "gnss_imu.gnss_covariance", "agreement.kalman_gnss_imu.position",
                 "gnss_imu.holdout"):
        assert checks[name] in ("pass", "warn"), name
    assert checks["gnss_imu.residuals.gnss_fixed"] == checks["gnss_imu.prior.l_gnss.x"] == "pass"
    assert "GNSS residual RMS E/N/U" in quality["figures"] and "GNSS hold-out RMSE 3D" in quality["figures"]
    assert report["software"].startswith("kls_fusion 0.")  # the version (and commit) that made the results
    # --until gnss_imu writes every trajectory format
    for name in TRAJECTORY_OUTPUTS:
        assert (out / name).exists(), name
    page = (out / "report.html").read_text()
    assert "<h2>Quality</h2>" in page and "gnss_imu.prior.l_gnss.x" in page


def test_the_holdout_figure_is_consistent_with_the_truth(good: tuple[int, dict, Path], dataset: Path) -> None:
    """The reported RMSE at the held-out fixes is the trajectory's distance from fixes it did not
    use: against the truth, (antenna - fix) = (antenna - true antenna) - (fix error), so the figure
    must be reproduced from the simulation's true antenna positions and fix errors."""
    import pickle

    from kls_fusion.evaluation.holdout import rmse
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory

    _, report, out = good
    rep = report["holdout"]
    truth = np.load(dataset / "truth" / "gnss.npz")
    used = np.flatnonzero(np.ones(len(truth["t_ns"]), dtype=bool))
    held_t = truth["t_ns"][used[4:-1:5]]  # every 5th fix (all 84 are fixed and used)
    assert rep["held_out"] == len(held_t) >= 15
    res = pickle.loads((out / "gnss_imu" / "result.pkl").read_bytes())
    idx = np.searchsorted(truth["t_ns"], held_t)
    antenna = AdjustedTrajectory(res).antenna_at(held_t)
    true_antenna, fix_error = truth["antenna_enu"][idx], truth["error_enu"][idx]
    rebuilt = rmse((antenna - true_antenna) - fix_error)
    figure = rep["steps"]["gnss_imu"]
    assert figure["n"] == rebuilt["n"]
    assert figure["3d_m"] == pytest.approx(rebuilt["3d_m"], rel=1e-6)
    assert figure["horizontal_m"] == pytest.approx(rebuilt["horizontal_m"], rel=1e-6)
    # a few cm on a short RTK run, and never better than the fixes' white noise allows: the held-out fix's
    # slowly varying error is shared with its neighbours (the trajectory follows it): the figure is
    # below the true antenna error
    true_error = rmse(antenna - true_antenna)
    assert 0.005 < figure["3d_m"] < 0.05 and figure["3d_m"] <= true_error["3d_m"]
    assert rep["interpolation"]["n"] == figure["n"] and 0.5 < figure["ratio_3d"] < 1.5


def test_the_summary_prints_the_verdict_and_key_figures(dataset: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    nolidar = tmp_path / "nolidar.yaml"
    dump_config(replace(load_config(dataset / "config.yaml"), topics={"points": ""}), nolidar)
    bag = tmp_path / "nopoints"
    _copy_bag(dataset / "bag", bag, drop="/scanner/points")
    rc, report = _process(bag, nolidar, tmp_path / "out")
    err = capsys.readouterr()
    assert rc == EXIT_OK
    assert "quality: " in err.err and "GNSS residual RMS E/N/U" in err.err
    assert "quality pass" in err.out or "quality warn" in err.out
    # a GNSS/IMU-only run writes every trajectory output, with a note saying so
    for name in TRAJECTORY_OUTPUTS:
        assert (tmp_path / "out" / name).exists(), name
    assert any("no LiDAR" in n for n in report["notes"]) and "no LiDAR" in err.err
    assert not (tmp_path / "out" / "cloud.laz").exists()


def test_a_points_topic_the_bag_lacks_is_refused_with_its_topics(dataset: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "nopoints"
    _copy_bag(dataset / "bag", bag, drop="/scanner/points")
    rc = main(["process", str(bag), "--config", str(dataset / "config.yaml"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == EXIT_ERROR and "Traceback" not in err
    assert "/scanner/points" in err and "/imu/data" in err and "topics.points" in err
    assert not (tmp_path / "o" / "kalman").exists()  # refused before any step ran


def test_wrong_lever_arm_fails_with_exit_3_and_is_accepted_on_request(dataset: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_config(dataset / "config.yaml")
    lever = list(cfg.extrinsics.l_gnss)
    lever[0] += 0.20
    path = _variant(dataset, tmp_path, "lever", extrinsics={"l_gnss": lever, "l_gnss_sigma": 0.005})
    out = tmp_path / "lever"
    rc, report = _process(dataset / "bag", path, out)
    err = capsys.readouterr().err
    assert rc == EXIT_QUALITY
    assert "quality control failed" in err and "gnss_imu.prior.l_gnss.x" in err and "--accept-quality" in err
    checks = _statuses(report)
    assert report["quality"]["status"] == "fail" and checks["gnss_imu.prior.l_gnss.x"] == "fail"
    # step 2 sees that the fixes do not fit the IMU's motion (a reset, its noise adaptation at the bound)
    assert any(status != "pass" for name, status in checks.items() if name.startswith("kalman."))
    for name in TRAJECTORY_OUTPUTS:  # every output is written before the error
        assert (out / name).exists(), name
    rc, again = _process(dataset / "bag", path, out, "--resume", "--accept-quality")
    assert rc == EXIT_OK
    assert again["quality"]["checks"] == report["quality"]["checks"]
    assert "accepted with --accept-quality" in capsys.readouterr().out


def test_imu_noise_100x_too_small_fails(dataset: Path, tmp_path: Path) -> None:
    imu = load_config(dataset / "config.yaml").imu
    path = _variant(dataset, tmp_path, "noise", imu={"gyro.noise_density": imu.gyro.noise_density / 100,
                                                     "accel.noise_density": imu.accel.noise_density / 100})
    rc, report = _process(dataset / "bag", path, tmp_path / "noise")
    assert rc == EXIT_QUALITY
    checks = _statuses(report)
    # the IMU's own sample-to-sample scatter is 100x the configured noise, whatever the trajectory absorbs:
    # the residuals fail against the configured sigmas, or (variance components on) the estimated factors do
    for g in ("gyro", "accel"):
        assert "fail" in (checks.get(f"gnss_imu.residuals.{g}"), checks.get(f"gnss_imu.variance_factor.{g}")), checks


def test_gnss_stamps_half_a_second_late_fail(dataset: Path, tmp_path: Path) -> None:
    bag = tmp_path / "shifted"
    _copy_bag(dataset / "bag", bag, shift_topic="/gnss/fix", shift_ns=500_000_000)
    rc, report = _process(bag, dataset / "config.yaml", tmp_path / "shift")
    assert rc == EXIT_QUALITY
    checks = _statuses(report)
    assert checks["gnss_imu.prior.imu_delay"] == "fail"
    assert checks["gnss_imu.gnss_covariance"] == "fail"


def test_a_holdout_of_one_is_a_usage_error(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["process", str(dataset / "bag"), "--config", str(dataset / "config.yaml"), "--out", str(tmp_path / "o"),
               "--holdout-gnss", "1"])
    assert rc == EXIT_ERROR and "--holdout-gnss" in capsys.readouterr().err


def _copy_bag(src: Path, dst: Path, *, drop: str | None = None, shift_topic: str | None = None,
              shift_ns: int = 0, swap_imu_xy: bool = False) -> None:
    """A copy of a bag without topic ``drop``, the header stamps of ``shift_topic`` moved by ``shift_ns``,
    with ``swap_imu_xy`` the IMU's x and y axes swapped (a driver's wrong axis mapping)."""
    with BagReader(src) as reader, BagWriter(dst) as writer:
        topics = [t for t in reader.topics if t != drop]
        for t in topics:
            writer.add_topic(t, reader.topics[t].msgtype)
        for topic, t_ns, raw, msgtype in reader.raw_messages(topics):
            if swap_imu_xy and topic == "/imu/data":
                msg = reader.deserialize(raw, msgtype)
                for v in (msg.angular_velocity, msg.linear_acceleration):
                    v.x, v.y = v.y, v.x
                writer.write(topic, t_ns, msg)
                continue
            if topic != shift_topic:
                writer.write_raw(topic, t_ns, raw)
                continue
            msg = reader.deserialize(raw, msgtype)
            stamp = msg.header.stamp
            ns = stamp.sec * 1_000_000_000 + stamp.nanosec + shift_ns
            msg.header.stamp = dataclasses.replace(stamp, sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
            writer.write(topic, t_ns, msg)


def test_swapped_imu_axes_end_with_exit_3_and_the_findings_of_step_2(dataset: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "swapped"
    _copy_bag(dataset / "bag", bag, swap_imu_xy=True)
    rc, report = _process(bag, dataset / "config.yaml", tmp_path / "swap")
    err = capsys.readouterr().err
    assert rc == EXIT_QUALITY and "Traceback" not in err
    if report.get("run", {}).get("status") == "failed":  # step 3 could not be solved: it names step 2's findings
        assert "What the steps before it found" in err and "kalman." in err
    else:  # solved: the verdict fails
        assert report["quality"]["status"] == "fail"
