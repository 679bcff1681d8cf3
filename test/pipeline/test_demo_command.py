"""``kls-fusion demo`` end to end on a 10 s car: simulate, process, evaluate both steps against one reference."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from kls_fusion.cli import main


def test_a_short_demo_simulates_processes_and_compares_the_steps(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--platform", "car", "--duration", "10", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "GNSS/IMU/LiDAR (final)" in text and "Step 6 (GNSS/IMU/LiDAR) against step 3" in text
    summary = json.loads((out / "demo.json").read_text())
    step3, final = summary["rows"][0], summary["rows"][1]
    assert step3["name"].startswith("GNSS/IMU (step 3)") and final["name"].startswith("GNSS/IMU/LiDAR")
    for key in ("eval_gnss_imu", "eval_final"):
        ev = json.loads((out / key / "evaluation.json").read_text())
        assert ev["inputs"]["reference"].endswith("reference.laz") and ev["inputs"]["mesh"].endswith("scene.ply")
        assert ev["mesh"]["planar_stats"]["5-95"]["n"] > 10_000
    rows = {r["figure"]: r for r in summary["step_comparison"]}
    # 10 s of data: the planes fix the heading that GNSS/IMU alone cannot see on a short straight run
    assert rows["heading RMSE"]["final"] < 0.2 * rows["heading RMSE"]["step3"]
    assert final["precision_sd_5_95_mm"] < step3["precision_sd_5_95_mm"]
