"""How honest the calibration 1-sigma of steps 3 and 6 are on simulated runs: RMS(error / sigma)
over seeds per calibration component, and the trajectory's (bench_sigma.py's figures).

    .venv/bin/python bench/bench_step_sigma.py --work DIR [--seeds 0 1 2 3] [--platform car]
        [--duration 12] [--points-per-second 20000] [--json FILE]

For each seed: ``kls-fusion simulate`` into DIR/sim_SEED (skipped when present), ``kls-fusion
process`` into DIR/out_SEED (skipped when its report.json exists), then the estimates of
report.json's ``gnss_imu`` / ``joint`` calibration against truth/calibration.yaml.  Components
held at their priors count with their prior sigma.  1 = honest; k seeds give the RMS a relative
standard error of ~1/sqrt(2k).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# report key (value, sigma) -> truth key and the unit factor report/truth
COMPONENTS = {
    "gyro_scale": ("gyro_scale_ppm", "gyro_scale_sigma_ppm", ("imu", "gyro_scale_ppm"), 1.0),
    "accel_scale": ("accel_scale_ppm", "accel_scale_sigma_ppm", ("imu", "accel_scale_ppm"), 1.0),
    "imu_delay": ("imu_delay_s", "imu_delay_sigma_s", ("imu", "delay_s"), 1.0),
    "l_gnss": ("l_gnss_m", "l_gnss_sigma_m", ("extrinsics", "l_gnss"), 1.0),
    "l_scanner": ("l_scanner_m", "l_scanner_sigma_m", ("extrinsics", "l_scanner"), 1.0),
    "boresight": ("boresight_rpy_deg", "boresight_sigma_deg", ("extrinsics", "boresight_rpy_deg"), 1.0),
}


def _run(cmd: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "kls_fusion", *cmd], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)


def normalized_errors(report: dict, truth: dict, step: str) -> dict[str, np.ndarray]:
    cal = report[step]["calibration"]
    out = {}
    for key, (v, s, (sec, tk), _) in COMPONENTS.items():
        if cal.get(v) is None or cal.get(s) is None:
            continue
        est = np.atleast_1d(np.asarray(cal[v], float))
        sig = np.atleast_1d(np.asarray(cal[s], float))
        tru = np.atleast_1d(np.asarray(truth[sec][tk], float))
        out[key] = (est - tru) / sig
    return out


def main() -> int:
    import pickle

    from kls_fusion.evaluation.trajectory_errors import sigma_consistency
    from kls_fusion.io.tum import read_tum

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--platform", default="car")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--points-per-second", type=float, default=20000.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    z: dict[str, dict[str, list[np.ndarray]]] = {"gnss_imu": {}, "joint": {}}
    for seed in args.seeds:
        sim, out = work / f"sim_{seed}", work / f"out_{seed}"
        if not (sim / "truth" / "calibration.yaml").exists():
            _run(["simulate", "--platform", args.platform, "--duration", str(args.duration), "--seed", str(seed),
                  "--points-per-second", str(args.points_per_second), "--out", str(sim)])
        if not (out / "report.json").exists():
            _run(["process", str(sim / "bag"), "--config", str(sim / "config.yaml"), "--out", str(out)])
        report = json.loads((out / "report.json").read_text())
        truth = yaml.safe_load((sim / "truth" / "calibration.yaml").read_text())
        traj = read_tum(sim / "truth" / "trajectory.tum")
        for step in ("gnss_imu", "joint"):
            if step not in report:
                continue
            for k, v in normalized_errors(report, truth, step).items():
                z[step].setdefault(k, []).append(v)
            with open(out / step / "result.pkl", "rb") as fh:
                res = pickle.load(fh)
            spread = res.pose_spread
            if spread is not None:
                c = sigma_consistency(res.poses(spread.t_ns), spread.position_sigma(), spread.attitude_sigma_deg(),
                                      spread.mean_attitude_sigma_deg(), traj)
                z[step].setdefault("position_enu (per-run RMS)", []).append(np.asarray(c["rms_normalized_position_enu"]))
                z[step].setdefault("attitude_enu (per-run RMS)", []).append(np.asarray(c["rms_normalized_attitude_enu"]))
    table: dict[str, dict[str, list[float]]] = {}
    print(f"{args.platform}, {args.duration:g} s, seeds {args.seeds}: RMS(error / sigma) over the seeds")
    for step, comps in z.items():
        print(f"  {step}")
        table[step] = {}
        for k, vals in comps.items():
            rms = np.sqrt(np.mean(np.square(np.stack(vals)), axis=0))
            table[step][k] = rms.tolist()
            print(f"    {k:28s} " + " / ".join(f"{x:.2f}" for x in rms))
    if args.json:
        Path(args.json).write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
