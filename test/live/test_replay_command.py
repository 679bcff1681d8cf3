"""``kls-fusion replay``: the live engine over a recorded bag, end to end, and its bad input."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import main
from kls_fusion.config import dump_config
from kls_fusion.io.tum import read_tum
from kls_fusion.live.feed import pose_errors
from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize, write_bag


def test_replay_writes_an_accurate_trajectory_and_its_report(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    run = synthesize(SyntheticSettings(duration_s=10.0, seed=9, initial_yaw_deg=130.0))
    bag = tmp_path / "bag"
    write_bag(run, str(bag), points_hz=5.0, points_per_message=500)
    cfg = tmp_path / "config.yaml"
    dump_config(run.config, cfg)
    out = tmp_path / "out"
    assert main(["replay", str(bag), "--config", str(cfg), "--out", str(out)]) == 0
    report = json.loads((out / "replay.json").read_text())
    est = read_tum(out / "trajectory.tum")
    assert report["poses"] == len(est) > 0.45 * len(run.imu)  # a pose per IMU sample once aligned (~4 s)
    assert report["duration_s"] == pytest.approx(10.0, abs=0.1) and report["throughput_x_realtime"] > 0
    err, _ = pose_errors(est, run.truth_at(est.t_ns))
    assert np.sqrt(np.mean(err**2)) < 0.06
    assert (out / "config.yaml").exists()


def test_a_missing_bag_is_an_error_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "config.yaml"
    dump_config(synthesize(SyntheticSettings(duration_s=1.0)).config, cfg)
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "no_bag"), "--config", str(cfg), "--out", str(out)]) == 1
    assert "does not exist" in capsys.readouterr().err and not out.exists()


def _bag_with_imu_stamps(run, path: Path, imu_stamps: np.ndarray) -> None:  # type: ignore[no-untyped-def]
    """The run as a bag whose IMU header stamps are ``imu_stamps`` (log times unchanged)."""
    from kls_fusion.io.bags import BagWriter
    from kls_fusion.types import ImuSamples
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.joint_state import frame_angles_to_msgs
    from msg_adapters.navsatfix import gnss_to_msgs

    events = [(t, "/imu/data", m) for t, m in zip(run.imu.t_ns.tolist(),
                                                  imu_to_msgs(ImuSamples(imu_stamps, run.imu.gyro, run.imu.accel)))]
    events += [(t + 50_000_000, "/gnss/fix", m) for t, m in zip(run.gnss.t_ns.tolist(), gnss_to_msgs(run.gnss))]
    events += [(t, "/scanner/frame_angle", m)
               for t, m in zip(run.frame_angles.t_ns.tolist(), frame_angles_to_msgs(run.frame_angles))]
    events.sort(key=lambda e: e[0])
    with BagWriter(str(path)) as w:
        w.add_topic("/imu/data", "sensor_msgs/msg/Imu")
        w.add_topic("/gnss/fix", "sensor_msgs/msg/NavSatFix")
        w.add_topic("/scanner/frame_angle", "sensor_msgs/msg/JointState")
        for t, topic, m in events:
            w.write(topic, t, m)


def test_good_replay_reports_its_checks(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = synthesize(SyntheticSettings(duration_s=8.0, seed=9, initial_yaw_deg=130.0))
    write_bag(run, str(tmp_path / "bag"))
    dump_config(run.config, tmp_path / "config.yaml")
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "bag"), "--config", str(tmp_path / "config.yaml"), "--out", str(out)]) == 0
    report = json.loads((out / "replay.json").read_text())
    assert report["quality"]["status"] == "pass" and report["resets"] == 0
    names = {c["check"]: c["status"] for c in report["checks"]}
    assert names["replay.aligned"] == "pass" and names["replay.final_state"] == "pass"
    assert names["replay.time_jumps"] == "pass"
    assert "quality: PASS" in capsys.readouterr().out


def test_imu_time_jump_ends_with_a_reason_and_exit_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """IMU header stamps 2 s back at 6 s of 12: the engine resets, the GNSS stamps then
    disagree with the IMU's; what was published is right, and the run says it failed."""
    run = synthesize(SyntheticSettings(duration_s=12.0, seed=9, initial_yaw_deg=130.0))
    stamps = run.imu.t_ns.copy()
    stamps[stamps >= run.settings.start_ns + 6 * 10**9] -= 2 * 10**9
    _bag_with_imu_stamps(run, tmp_path / "bag", stamps)
    dump_config(run.config, tmp_path / "config.yaml")
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "bag"), "--config", str(tmp_path / "config.yaml"), "--out", str(out)]) == 3
    err = " ".join(capsys.readouterr().err.split())  # the CLI wraps its error paragraph
    assert "IMU stamps jumped back 1.998 s" in err and "replay.final_state" in err and "ahead of the IMU's" in err
    report = json.loads((out / "replay.json").read_text())
    assert report["resets"] == 1 and report["quality"]["status"] == "fail"
    assert {c["check"]: c["status"] for c in report["checks"]}["replay.time_jumps"] == "warn"
    est = read_tum(out / "trajectory.tum")
    assert len(est) == report["poses"] > 500
    e, _ = pose_errors(est, run.truth_at(est.t_ns))
    assert e.max() < 0.1  # no pose metres off (before: 6.3 m RMS, 17.6 m max, exit 0)


def test_never_aligned_is_exit_3_with_the_reason(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """1 Hz GNSS, no encoder, a parked car: 0 poses, the reason in words, exit 3."""
    from kls_fusion.sim.analytic_run import AUTOMOTIVE_IMU

    run = synthesize(SyntheticSettings(duration_s=10.0, seed=1, imu_rate_hz=100.0, gnss_rate_hz=1.0,
                                       rotate_head=False, speed=0.0, wiggle_amplitude=0.0, **AUTOMOTIVE_IMU))
    write_bag(run, str(tmp_path / "bag"))
    dump_config(run.config, tmp_path / "config.yaml")
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "bag"), "--config", str(tmp_path / "config.yaml"), "--out", str(out)]) == 3
    err = " ".join(capsys.readouterr().err.split())
    assert "0 poses published" in err and "not aligned after 10.0 s of IMU" in err
    report = json.loads((out / "replay.json").read_text())
    assert report["poses"] == 0 and report["quality"]["status"] == "fail"
    assert (out / "trajectory.tum").exists()


def test_a_gnss_topic_without_messages_is_an_input_error(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    run = synthesize(SyntheticSettings(duration_s=3.0))
    write_bag(dataclasses.replace(run, gnss=run.gnss.select(slice(0, 0))), str(tmp_path / "bag"))
    dump_config(run.config, tmp_path / "config.yaml")
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "bag"), "--config", str(tmp_path / "config.yaml"), "--out", str(out)]) == 1
    err = " ".join(capsys.readouterr().err.split())
    assert "/gnss/fix has 0 messages" in err and not out.exists()


def test_isolated_bad_imu_messages_are_left_out_and_reported_as_process_does(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One NaN IMU reading and one truncated Imu message: process drops them and goes on, and so
    does replay (it reported nothing and refused the whole bag before)."""
    from kls_fusion.io.bags import BagReader, BagWriter
    from kls_fusion.types import ImuSamples
    from msg_adapters.imu import imu_to_msgs
    from msg_adapters.typesys import jazzy_typestore

    run = synthesize(SyntheticSettings(duration_s=10.0, seed=9, initial_yaw_deg=130.0))
    clean = tmp_path / "clean"
    write_bag(run, str(clean), points_hz=5.0, points_per_message=500)
    gyro = run.imu.gyro.copy()
    gyro[2000, 1] = np.nan
    nan_msg = imu_to_msgs(ImuSamples(run.imu.t_ns[2000:2001], gyro[2000:2001], run.imu.accel[2000:2001]))[0]
    bag = tmp_path / "bad"
    k = 0
    with BagReader(clean) as reader, BagWriter(str(bag)) as writer:
        for topic, info in reader.topics.items():
            writer.add_topic(topic, info.msgtype)
        for topic, t_log, raw, _ in reader.raw_messages():
            raw = bytes(raw)
            if topic == "/imu/data":
                if k == 2000:
                    raw = bytes(jazzy_typestore().serialize_cdr(nan_msg, "sensor_msgs/msg/Imu"))
                elif k == 3000:
                    raw = raw[:20]  # truncated
                k += 1
            writer.write_raw(topic, t_log, raw)
    cfg = tmp_path / "config.yaml"
    dump_config(run.config, cfg)
    out = tmp_path / "out"
    assert main(["replay", str(bag), "--config", str(cfg), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "/imu/data: 1 of" in err and "unusable and left out" in err and "message 3000" in err
    report = json.loads((out / "replay.json").read_text())
    assert report["inputs"]["/imu/data"]["left_out"] == 1
    assert report["inputs"]["/imu/data"]["unusable_samples"] == 1
    est = read_tum(out / "trajectory.tum")
    err_m, _ = pose_errors(est, run.truth_at(est.t_ns))
    assert np.sqrt(np.mean(err_m**2)) < 0.06
