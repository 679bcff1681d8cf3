"""The seed runs shared by the seed sweep (bench_seeds.py) and the sigma honesty sweep (bench_honesty.py):
simulate one randomized run, process it as a user does, and compare the result with the run's truth."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def simulate_run(platform: str, seed: int, variant: str, duration: float, pps: float, out: Path,
                 overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Simulate (no reference cloud, no scene files: the sweep evaluates trajectories) -> the variant's draws."""
    from kls_fusion.sim.dataset import SimSettings, simulate

    st = SimSettings(platform=platform, duration=duration, seed=seed, variant=variant, points_per_second=pps,
                     reference_cloud=False, write_scene=False, **(overrides or {}))
    res = simulate(st, out)
    v = res.variation
    return {"noise_factor": v.noise_factor, "gnss_model": v.gnss.kind, "gnss_tau_s": v.gnss.tau_s,
            "boresight_nominal_deg": [float(a) for a in v.boresight_nominal_deg], "imu_delay_s": v.imu_delay_s,
            "sim_wall_s": res.wall_time_s}


def process_run(ds: Path, out: Path, until: str, config: Path | None = None) -> tuple[int, str, float]:
    """``kls-fusion process`` of the dataset ``ds`` as a user runs it (with ``config``, else the dataset's
    config.yaml) into ``out``; its output in ``out``.log beside it.  (exit status, last stderr line, wall s)."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "kls_fusion", "process", str(ds / "bag"), "--config",
           str(config or ds / "config.yaml"), "--out", str(out), "--until", until]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("[")]
    return proc.returncode, (lines[-1] if lines else ""), time.perf_counter() - t0


def _z(est: Any, sig: Any, true: Any) -> np.ndarray | None:
    if est is None or sig is None:
        return None
    e, s, t = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (est, sig, true))
    return ((e - t) / np.where(s > 0, s, np.nan)).ravel()


def calibration_z(cal: dict[str, Any], truth_dir: Path) -> dict[str, np.ndarray]:
    """Each estimated calibration parameter's (estimate - truth) / reported sigma, from a calibration
    section (``cal``: report.json's or calibration.yaml's keys): the bias knots against the true bias at
    their times, the boresight as Log(M_true^T M_est) in scanner axes.  Groups without an estimate are left out."""
    import yaml

    from kls_fusion.geometry.so3 import euler_zyx_to_matrix, log

    tru = yaml.safe_load((truth_dir / "calibration.yaml").read_text())
    ti, te = tru["imu"], tru["extrinsics"]
    z = {"imu_delay": _z(cal.get("imu_delay_s"), cal.get("imu_delay_sigma_s"), ti["delay_s"]),
         "gyro_scale": _z(cal.get("gyro_scale_ppm"), cal.get("gyro_scale_sigma_ppm"), ti["gyro_scale_ppm"]),
         "accel_scale": _z(cal.get("accel_scale_ppm"), cal.get("accel_scale_sigma_ppm"), ti["accel_scale_ppm"]),
         "l_gnss": _z(cal.get("l_gnss_m"), cal.get("l_gnss_sigma_m"), te["l_gnss"])}
    kt = cal.get("bias_knot_times_s")
    if kt is not None and (truth_dir / "biases.npz").exists():
        b = np.load(truth_dir / "biases.npz")
        t = (b["t_ns"] - int(tru["start_time_ns"])) * 1e-9
        for name in ("gyro_bias", "accel_bias"):
            if cal.get(name) is not None and cal.get(f"{name}_sigma") is not None:
                true_b = np.stack([np.interp(kt, t, b[name][:, i]) for i in range(3)], axis=1)
                z[name] = _z(cal[name], cal[f"{name}_sigma"], true_b)
    if cal.get("l_scanner_m") is not None:
        z["l_scanner"] = _z(cal["l_scanner_m"], cal.get("l_scanner_sigma_m"), te["l_scanner"])
    if cal.get("boresight_rpy_deg") is not None and cal.get("boresight_sigma_deg") is not None:
        M_est = euler_zyx_to_matrix(*np.radians(cal["boresight_rpy_deg"]))
        err = np.degrees(log(np.asarray(te["M_scanner"]).T @ M_est))
        z["boresight"] = err / np.asarray(cal["boresight_sigma_deg"], dtype=float)
    return {k: v for k, v in z.items() if v is not None}


def evaluate_run(out: Path, truth_dir: Path) -> dict[str, Any]:
    from kls_fusion.evaluation.evaluate import evaluate_trajectory

    traj = out / "trajectory.tum"
    if not traj.exists():
        return {}
    s = evaluate_trajectory(traj, truth_dir).summary
    res = {"position_3d_rmse_m": s["position_3d"]["rmse"], "heading_rmse_deg": s["heading_deg"]["rmse"],
           "roll_rmse_deg": s["roll_deg"]["rmse"], "pitch_rmse_deg": s["pitch_deg"]["rmse"]}
    if "about_gnss_datum" in s:
        res["about_datum_3d_rmse_m"] = s["about_gnss_datum"]["position_3d_rmse_m"]
        res["datum_offset_3d_m"] = s["about_gnss_datum"]["offset_3d_m"]
    rep = out / "report.json"
    if rep.exists():
        q = json.loads(rep.read_text()).get("quality")
        if isinstance(q, dict):  # the quality section: its status and the failed checks
            failed = [c["check"] for c in q.get("checks", []) if c.get("status") == "fail"]
            res["verdict"] = str(q.get("status", "-")) + (f" ({', '.join(failed[:3])})" if failed else "")
    return res
