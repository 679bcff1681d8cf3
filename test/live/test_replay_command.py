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
from kls_fusion.live.synthetic import SyntheticSettings, synthesize, write_bag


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
    err, _ = pose_errors(est, run.truth)
    assert np.sqrt(np.mean(err**2)) < 0.06
    assert (out / "config.yaml").exists()


def test_a_missing_bag_is_an_error_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "config.yaml"
    dump_config(synthesize(SyntheticSettings(duration_s=1.0)).config, cfg)
    out = tmp_path / "out"
    assert main(["replay", str(tmp_path / "no_bag"), "--config", str(cfg), "--out", str(out)]) == 1
    assert "does not exist" in capsys.readouterr().err and not out.exists()
