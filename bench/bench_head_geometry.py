"""Head geometry from simulated car runs: the axis tilt ``calibrate`` recovers and the encoder zero
offset the final trajectory's vehicle frame gives (report.json ``vehicle_frame``), against the truth.

    .venv/bin/python bench/bench_head_geometry.py [--seeds 3] [--duration 90] [--work DIR]

Per seed a car run (``simulate``, variant random-tilt with the tilt drawn up to 0.5 deg at a random
azimuth and the encoder offset up to 1 deg, few scanner points) is written into --work;
``calibrate`` runs on its IMU and encoder (moving base), ``process`` to step 3 with its fragment
merged into the run's config (the encoder offset stays the configured 0).  Prints per seed the true and recovered values (deg)
and the largest errors; the tilt also as fitted to step 3's trajectory (report.json
``vehicle_frame.axis_tilt``, which the vehicle-frame fit of the encoder offset uses where observable).
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=90.0)
    parser.add_argument("--work", default=None, help="folder for the simulated runs (default: a temporary one)")
    args = parser.parse_args()

    import warnings

    import yaml

    from kls_fusion.commands.calibrate import calibrate_from_data, latitude_deg
    from kls_fusion.config import load_config, replace
    from kls_fusion.geometry import so3
    from kls_fusion.io.sensor_data import load_sensor_data
    from kls_fusion.pipeline.process import process
    from kls_fusion.sim.dataset import SimSettings, simulate

    warnings.simplefilter("ignore", UserWarning)  # the simulated config's 90 deg boresight note
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_head_"))
    print(f"{'seed':>4s} | {'tilt x, y deg (true)':>22s} {'calibrate':>18s} {'err':>7s} | "
          f"{'step 3 fit err':>14s} {'sig':>6s} | {'offset deg (true)':>17s} {'step 3':>8s} {'err':>7s} {'sig':>6s} | "
          f"{'s':>5s}")
    worst_tilt, worst_fit, worst_offset = 0.0, 0.0, 0.0
    for seed in range(args.seeds):
        rng = np.random.default_rng(1000 + seed)
        tilt_deg, offset_deg = float(rng.uniform(0.05, 0.5)), float(rng.uniform(-1.0, 1.0))
        t0 = time.perf_counter()
        out = work / f"car{seed}"
        if not (out / "truth" / "calibration.yaml").exists():
            simulate(SimSettings(platform="car", seed=seed, duration=args.duration, variant="random-tilt",
                                 axis_tilt_deg=tilt_deg, encoder_offset_deg=offset_deg,
                                 points_per_second=2000.0, reference_cloud=False), out)
        truth = yaml.safe_load((out / "truth" / "calibration.yaml").read_text())
        R_hi = np.asarray(truth["extrinsics"]["R_head_imu"], dtype=float)
        true_tilt = np.degrees(so3.log(R_hi)[:2])
        cfg = load_config(out / "config.yaml")
        data = load_sensor_data(out / "bag", cfg, points=False)
        cal = calibrate_from_data(data.imu, data.frame_angles, cfg, latitude=latitude_deg(cfg, data.gnss))
        frag = cal.to_config_fragment(cfg.imu)["kls_fusion"]["ros__parameters"]
        est_tilt = np.asarray(frag["extrinsics"].get("axis_tilt_deg", [math.nan, math.nan]), dtype=float)
        d_tilt = float(np.max(np.abs(est_tilt - true_tilt)))
        run_cfg = replace(cfg, imu=frag["imu"], extrinsics=frag["extrinsics"])  # the fragment merged in
        report = process(out / "bag", run_cfg, work / f"run{seed}", until="gnss_imu", resume=True,
                         log=lambda s: None)
        vf = report.get("vehicle_frame", {})
        fit = vf.get("axis_tilt", {})
        fit_tilt = np.asarray(fit.get("axis_tilt_deg", [math.nan, math.nan]), dtype=float)
        d_fit = float(np.max(np.abs(fit_tilt - true_tilt)))
        fit_sig = float(np.max(fit.get("axis_tilt_sigma_deg", [math.nan])))
        est_off = vf.get("encoder_offset_deg_estimate")
        sig_off = vf.get("encoder_offset_correction_sigma_deg")
        true_off = float(truth["extrinsics"].get("encoder_offset_deg", offset_deg))
        d_off = abs(est_off - true_off) if est_off is not None else math.nan
        worst_tilt, worst_fit, worst_offset = max(worst_tilt, d_tilt), max(worst_fit, d_fit), max(worst_offset, d_off)
        print(f"{seed:4d} | {true_tilt[0]:+10.4f} {true_tilt[1]:+10.4f} {est_tilt[0]:+8.4f} {est_tilt[1]:+8.4f} "
              f"{d_tilt:7.4f} | {d_fit:14.4f} {fit_sig:6.4f} | {true_off:+17.4f} {est_off if est_off is not None else math.nan:+8.4f} {d_off:7.4f} "
              f"{sig_off if sig_off is not None else math.nan:6.4f} | {time.perf_counter() - t0:5.0f}")
    print(f"largest error: axis tilt {worst_tilt:.4f} deg (calibrate), {worst_fit:.4f} deg (fit to step 3's "
          f"trajectory), encoder offset {worst_offset:.4f} deg (vehicle frame of step 3)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
