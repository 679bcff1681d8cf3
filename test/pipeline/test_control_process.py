"""``kls-fusion process --control`` on a short simulated car run with known truth: the simulator's control
surfaces of the scene (3 mm survey error) and a surface far from the route.  The GNSS datum error of the
run (its fixed epochs' mean error, several cm up) is removed where the ground control faces, the far
surface is reported unmatched (not dropped), and the report carries every item and the control checks."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from kls_fusion.cli import main
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.tum import read_tum
from kls_fusion.sim.control import ControlPatch, control_surfaces, write_control_geojson
from kls_fusion.sim.dataset import SimSettings, simulate

pytestmark = pytest.mark.slow


def _mean_error(traj: Path, truth: Path) -> np.ndarray:
    est, tru = read_tum(traj), read_tum(truth)
    t = est.t_ns[(est.t_ns > tru.t_ns[0]) & (est.t_ns < tru.t_ns[-1])]
    p_true = np.column_stack([np.interp(t, tru.t_ns, tru.p[:, k]) for k in range(3)])
    p_est = np.column_stack([np.interp(t, est.t_ns, est.p[:, k]) for k in range(3)])
    out: np.ndarray = np.mean(p_est - p_true, axis=0)
    return out


def test_process_with_control_removes_the_vertical_datum_error(tmp_path: Path) -> None:
    settings = SimSettings(platform="car", duration=12.0, seed=1, points_per_second=60_000.0)
    sim = simulate(settings, tmp_path / "sim")
    path, _ = sim.truth.pose(np.linspace(0.5, 11.5, 200))
    patches = control_surfaces(sim.scene, path, count=4, sigma=0.003, seed=1)
    far = ControlPatch("far", np.array([[500, 500, 0], [502, 500, 0], [502, 502, 0], [500, 502, 0]], float),
                       np.array([0, 0, 1.0]), 0.003, 0.0, "ground")
    f = write_control_geojson(tmp_path / "control.geojson", patches + [far], LocalFrame(settings.site_origin_lla))
    out = tmp_path / "run"
    code = main(["process", str(tmp_path / "sim" / "bag"), "--config", str(tmp_path / "sim" / "config.yaml"),
                 "--out", str(out), "--until", "joint", "--control", str(f), "--accept-quality"])
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    ctrl = rep["control"]
    assert ctrl["control_surfaces"]["far"]["status"] == "unmatched"
    used = {k: v for k, v in ctrl["control_surfaces"].items() if v["status"] == "used"}
    assert used and all(abs(v["mean_m"]) < 0.005 for v in used.values()), used
    names = {c["check"]: c for c in rep["quality"]["checks"]}
    assert names["control.unmatched"]["status"] == "warn" and "far" in names["control.unmatched"]["reason"]
    truth = tmp_path / "sim" / "truth" / "trajectory.tum"
    e3 = _mean_error(out / "gnss_imu" / "trajectory.tum", truth)
    e6 = _mean_error(out / "trajectory.tum", truth)
    assert abs(e3[2]) > 0.02, e3  # the run's GNSS datum error, up
    assert abs(e6[2]) < 0.01, (e3, e6)
