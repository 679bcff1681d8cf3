"""Step 3 started from misstated sigmas, with and without variance-component estimation, on the
analytic GNSS/IMU truth of kls_fusion/sim/gnss_imu_truth.py (8 s, 400 Hz, seed 0).

    .venv/bin/python bench/bench_variance_components.py [--knots 0] [--cases "30 1" "1 0.0333" ...]

A case "k_imu k_gnss" configures the IMU noise densities k_imu times and the GNSS sigmas k_gnss
times the truth.  Prints, with solver.variance_components off and on, the position RMSE per axis
(mm), the rotation RMSE about map E/N/U (mdeg) and the estimated sigma factors.  ``--knots``:
solver.knot_spacing_s (0 = the IMU period, the default; 0.01 leaves the IMU rows redundancy).

    .venv/bin/python bench/bench_variance_components.py --runs --work DIR [--platform car] [--seeds 1,2]
        [--factors 0.0333,0.1,10,30] [--duration 30] [--until gnss_imu] [--set KEY=VALUE ...]

``--runs``: simulated runs of ``simulate --variant random`` (the datasets of ``bench_honesty.py``,
DIR/ds/PLATFORM_sSEED), each processed with the IMU noise densities (gyro and accelerometer) of the
config set to the simulated ones (the datasheet's times the run's noise factor), to the datasheet's
(the config as simulated) and to the simulated ones times each of ``--factors``.  Printed per run and
configuration: exit status, position 3D RMSE against the truth, heading RMSE, their ratios to the
run configured with the simulated noise and the estimated gyro / accelerometer sigma factors.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = ["1 1", "10 1", "0.1 1", "30 1", "0.0333 1", "1 10", "1 0.1", "1 30", "1 0.0333"]


def run(k_imu: float, k_gnss: float, on: bool, knots: float) -> tuple[np.ndarray, np.ndarray, dict]:
    from kls_fusion.config import Config, replace
    from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu
    from kls_fusion.geometry import so3
    from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init

    ds = make_dataset(8.0, 400.0, 7.0, seed=0)
    ds.epochs.cov[:] *= k_gnss**2
    cfg = replace(Config(), extrinsics={"l_gnss": (ds.l_gnss + [0.02, -0.01, 0.03]).tolist()},
                  imu={"gyro.noise_density": 1e-4 * k_imu, "accel.noise_density": 1e-3 * k_imu},
                  solver={"variance_components": on, "knot_spacing_s": knots}, gnss={"correlated.fraction": 0.0})
    res = adjust_gnss_imu(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds))
    tt = ds.imu.t_ns[40:-40] - int(ds.delay_s * 1e9)
    est, tru = res.poses(tt), ds.true_poses(tt)
    dp = np.sqrt(np.mean((est.p - tru.p) ** 2, axis=0))
    dR = so3.log(so3.quat_to_matrix(est.q) @ np.swapaxes(so3.quat_to_matrix(tru.q), 1, 2))
    vf = res.to_report()["variance_factors"] or {"groups": {}}
    return dp, np.degrees(np.sqrt(np.mean(dR**2, axis=0))), {g: d["sigma_factor"] for g, d in vf["groups"].items()}


def noise_cases(truth_imu: dict[str, float], factors: list[float]) -> list[tuple[str, float]]:
    """(label, multiplier of the datasheet densities) per configuration: the simulated noise, the
    datasheet, the simulated noise times each factor."""
    k = float(truth_imu["noise_factor"])
    return [("simulated", k), ("datasheet", 1.0)] + [(f"simulated x{f:g}", k * f) for f in factors]


def process_cases(args: argparse.Namespace) -> int:
    """``--runs``: the simulated runs processed from misstated IMU noise densities (module docstring)."""
    import json
    import shutil

    import yaml

    sys.path.insert(0, str(ROOT / "bench"))
    from bench_honesty import process_once
    from bench_seeds import evaluate_run, simulate_run

    work = Path(args.work)
    factors = [float(f) for f in args.factors.split(",") if f]
    rows = []
    for seed in [int(s) for s in args.seeds.split(",") if s]:
        ds = work / "ds" / f"{args.platform}_s{seed}"
        if not (ds / "truth" / "calibration.yaml").exists():
            shutil.rmtree(ds, ignore_errors=True)
            simulate_run(args.platform, seed, "random", args.duration, args.points_per_second, ds)
        ti = yaml.safe_load((ds / "truth" / "calibration.yaml").read_text())["imu"]
        ref: dict[str, float] = {}
        for label, mult in noise_cases(ti, factors):
            tag = "noise_" + label.replace("simulated x", "x").replace(" ", "_")
            out = work / tag / f"{args.platform}_s{seed}"
            sets = [f"imu.gyro.noise_density={ti['datasheet_gyro_noise_density'] * mult:.6e}",
                    f"imu.accel.noise_density={ti['datasheet_accel_noise_density'] * mult:.6e}", *args.set]
            rc = process_once(ds, out, sets, args.until)
            ev = evaluate_run(out, ds / "truth")
            rep = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
            step = rep.get("joint") if isinstance(rep.get("joint"), dict) else rep.get("gnss_imu", {})
            groups = ((step or {}).get("variance_factors") or {}).get("groups", {})
            pos, head = ev.get("position_3d_rmse_m", float("nan")), ev.get("heading_rmse_deg", float("nan"))
            if label == "simulated":
                ref = {"pos": pos, "head": head}
            row = {"seed": seed, "config": label, "noise_x_datasheet": mult, "exit": rc, "position_3d_rmse_m": pos,
                   "heading_rmse_deg": head, "position_ratio": pos / ref["pos"], "heading_ratio": head / ref["head"],
                   "sigma_factors": {g: groups.get(g, {}).get("sigma_factor") for g in ("gyro", "accel")}}
            rows.append(row)
            sf = row["sigma_factors"]
            print(f"{args.platform} {seed}  {label:<18} noise x{mult:7.3f}  exit {rc}  position {1e3 * pos:6.1f} mm "
                  f"({row['position_ratio']:.2f})  heading {head:.4f} deg ({row['heading_ratio']:.2f})  sigma factors "
                  f"gyro {sf['gyro'] or float('nan'):.3g} accel {sf['accel'] or float('nan'):.3g}", flush=True)
    worst = max((max(r["position_ratio"], r["heading_ratio"]) for r in rows), default=float("nan"))
    print(f"largest ratio to the run with the simulated noise (position or heading): {worst:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--knots", type=float, default=0.0)
    ap.add_argument("--cases", nargs="+", default=CASES)
    ap.add_argument("--runs", action="store_true", help="simulated runs from misstated IMU noise (see the docstring)")
    ap.add_argument("--work", default="data/noise_cases")
    ap.add_argument("--platform", default="car")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--factors", default="0.0333,0.1,10,30")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--points-per-second", type=float, default=20000.0)
    ap.add_argument("--until", default="gnss_imu")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.runs:
        return process_cases(args)
    print(f"knot spacing {args.knots:g} s (0: the IMU period)")
    for case in args.cases:
        k_imu, k_gnss = map(float, case.split())
        for on in (False, True):
            dp, dr, f = run(k_imu, k_gnss, on, args.knots)
            fs = ", ".join(f"{g} {v:.3g}" for g, v in f.items())
            print(f"  IMU x{k_imu:g} GNSS x{k_gnss:g} vce {'on ' if on else 'off'}: position "
                  + " / ".join(f"{x * 1e3:.1f}" for x in dp) + " mm, rotation "
                  + " / ".join(f"{x * 1e3:.1f}" for x in dr) + f" mdeg  {fs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
