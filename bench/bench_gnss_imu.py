"""Benchmark of step 3 (GNSS/IMU batch adjustment) on synthetic car runs of 1..7 minutes.

    .venv/bin/python bench/bench_gnss_imu.py --minutes 1 2 4 7 [--imu-rate 400] [--gnss-rate 7]

Each duration runs in its own subprocess (so the peak RSS is its own) and prints: unknowns,
LM iterations, time per iteration (assemble / solve / evaluate), initial fit, covariance
and total time, peak RSS, and position / attitude errors against the analytic truth; the
last line gives how the total time grows with duration (log-log slope).  The truth
generator is kls_fusion/sim/gnss_imu_truth.py (car at 8 m/s with turns, head at
+-150 deg/s reversing every 15 s, noisy IMU with scale/bias/2 ms delay, 7 Hz GNSS 1-2 cm).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_one(minutes: float, imu_rate: float, gnss_rate: float) -> dict:
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from kls_fusion.config import Config, replace
    from kls_fusion.estimation.solver.sparse_solver import HAVE_CHOLMOD
    from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu
    from kls_fusion.geometry import so3
    from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init

    t0 = time.perf_counter()
    ds = make_dataset(minutes * 60.0, imu_rate, gnss_rate, seed=7)
    init = perturbed_init(ds, pos_err=0.05, rot_err_deg=0.3)
    cfg = replace(Config(), extrinsics={"l_gnss": (ds.l_gnss + [0.02, -0.01, 0.03]).tolist()})
    t_data = time.perf_counter() - t0
    t1 = time.perf_counter()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    res = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, init)
    t_total = time.perf_counter() - t1
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    tt = ds.imu.t_ns[100:-100:4] - int(ds.delay_s * 1e9)
    est, tru = res.poses(tt), ds.true_poses(tt)
    dp = est.p - tru.p
    dR = so3.log(np.swapaxes(so3.quat_to_matrix(tru.q), 1, 2) @ so3.quat_to_matrix(est.q))
    hist = res.lm["history"][1:]
    cal = res.to_report()["calibration"]
    return {
        "minutes": minutes,
        "backend": "cholmod" if HAVE_CHOLMOD else "superlu",
        "n_imu": len(ds.imu),
        "n_unknowns": res.info["n_unknowns"],
        "iterations": len(hist),
        "converged": res.lm["converged"],
        "time_per_iteration_s": float(np.mean([h["time_s"] for h in hist])),
        "assemble_s": float(np.mean([h["assemble_s"] for h in hist])),
        "solve_s": float(np.mean([h["solve_s"] for h in hist])),
        "evaluate_s": float(np.mean([h["evaluate_s"] for h in hist])),
        "initial_fit_s": res.info["initial_fit_s"],
        "covariance_s": res.info["covariance_s"],
        "total_s": t_total,
        "cpu_s": cpu,
        "load_average_1min": os.getloadavg()[0],
        "synthetic_data_s": t_data,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "pos_rmse_m": np.sqrt(np.mean(dp**2, axis=0)).tolist(),
        "rot_rmse_deg": np.degrees(np.sqrt(np.mean(dR**2, axis=0))).tolist(),
        "gyro_scale_err_ppm": (np.array(cal["gyro_scale_ppm"]) - ds.gyro_scale * 1e6).tolist(),
        "gyro_scale_sigma_ppm": cal["gyro_scale_sigma_ppm"],
        "delay_err_ms": (cal["imu_delay_s"] - ds.delay_s) * 1e3,
        "delay_sigma_ms": cal["imu_delay_sigma_s"] * 1e3,
        "l_gnss_err_m": (np.array(cal["l_gnss_m"]) - ds.l_gnss).tolist(),
        "l_gnss_sigma_m": cal["l_gnss_sigma_m"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 2.0, 4.0, 7.0])
    ap.add_argument("--imu-rate", type=float, default=400.0)
    ap.add_argument("--gnss-rate", type=float, default=7.0)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.minutes[0], args.imu_rate, args.gnss_rate)))
        return 0
    rows = []
    for m in args.minutes:
        out = subprocess.run(
            [sys.executable, __file__, "--one", "--minutes", str(m), "--imu-rate", str(args.imu_rate),
             "--gnss-rate", str(args.gnss_rate)],
            capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])),
        )
        if out.returncode != 0:
            print(out.stderr, file=sys.stderr)
            return 1
        row = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(
            f"{m:4.1f} min  imu {row['n_imu']:7d}  unknowns {row['n_unknowns']:8d}  it {row['iterations']:2d}"
            f"  {row['time_per_iteration_s']:6.2f} s/it (asm {row['assemble_s']:.2f} solve {row['solve_s']:.2f}"
            f" eval {row['evaluate_s']:.2f})  fit {row['initial_fit_s']:.1f}  cov {row['covariance_s']:.1f}"
            f"  total {row['total_s']:6.1f} s (cpu {row['cpu_s']:.1f} s, load {row['load_average_1min']:.1f})"
            f"  peak {row['peak_rss_mb']:6.0f} MB  [{row['backend']}]"
        )
        print(
            f"          pos rmse {[round(x * 1000, 1) for x in row['pos_rmse_m']]} mm  rot rmse "
            f"{[round(x, 4) for x in row['rot_rmse_deg']]} deg  gyro scale err {[round(x) for x in row['gyro_scale_err_ppm']]}"
            f" +- {[round(x) for x in row['gyro_scale_sigma_ppm']]} ppm  delay err {row['delay_err_ms']:.2f}"
            f" +- {row['delay_sigma_ms']:.2f} ms  l_g err {[round(x * 1000, 1) for x in row['l_gnss_err_m']]}"
            f" +- {[round(x * 1000, 1) for x in row['l_gnss_sigma_m']]} mm",
            flush=True,
        )
    if len(rows) >= 2:
        import numpy as np

        x = np.log([r["minutes"] for r in rows])
        y = np.log([r["total_s"] for r in rows])
        print(f"time grows as duration^{np.polyfit(x, y, 1)[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
