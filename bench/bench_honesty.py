"""How honest the reported sigmas are on randomized simulated runs: RMS(error / sigma) per calibration
parameter and for the trajectory, per step, over seeds; with the runs' accuracy and verdicts.

    .venv/bin/python bench/bench_honesty.py --work DIR [--platforms car,bike] [--seeds 1,2,3,4]
        [--duration 30] [--until joint] [--tag NAME] [--set solver.variance_components=true ...]
        [--json FILE]

For every platform and seed: ``simulate --variant random`` into DIR/ds/PLATFORM_sSEED (skipped when
present; the config stays the nominal one), ``kls-fusion process`` with the dataset's config plus the
``--set`` overrides into DIR/TAG/PLATFORM_sSEED (skipped when its report.json exists), then per step
(``gnss_imu``, ``joint``) each calibration parameter's (estimate - truth) / reported sigma (the bias
knots against the true bias at their times; the boresight as Log(M_true^T M_est)) and the trajectory's
RMS(error / sigma) per axis (E / N / U, attitude about E / N / U) from the step's posterior samples.
Printed: per run the exit status, the failed checks, position and heading RMSE and the largest
calibration |z|; then per step and group RMS(z) pooled over the seeds' components and the largest |z|.
1 = honest, > 1 optimistic; 4 seeds x 3 axes give RMS(z) a relative standard error of ~20 %.
"""
from __future__ import annotations

import argparse
import json
import pickle
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from seed_runs import calibration_z, evaluate_run, process_run, simulate_run  # noqa: E402

GROUPS = ("imu_delay", "gyro_scale", "accel_scale", "l_gnss", "gyro_bias", "accel_bias", "l_scanner", "boresight")


def trajectory_z(out: Path, step: str, truth_dir: Path) -> dict[str, np.ndarray]:
    from kls_fusion.evaluation.trajectory_errors import sigma_consistency
    from kls_fusion.io.tum import read_tum

    path = out / step / "result.pkl"
    if not path.exists():
        return {}
    with open(path, "rb") as fh:
        res = pickle.load(fh)
    spread = getattr(res, "pose_spread", None)
    if spread is None:
        return {}
    c = sigma_consistency(res.poses(spread.t_ns), spread.position_sigma(), spread.attitude_sigma_deg(),
                          spread.mean_attitude_sigma_deg(), read_tum(truth_dir / "trajectory.tum"))
    return {"position_enu": np.asarray(c["rms_normalized_position_enu"]),
            "attitude_enu": np.asarray(c["rms_normalized_attitude_enu"])}


def _override(cfg_path: Path, dst: Path, sets: list[str]) -> Path:
    doc = yaml.safe_load(cfg_path.read_text())
    params = doc["kls_fusion"]["ros__parameters"]
    for item in sets:
        key, _, value = item.partition("=")
        node = params
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = yaml.safe_load(value)
    dst.write_text(yaml.safe_dump(doc))
    return dst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True)
    ap.add_argument("--platforms", default="car,bike")
    ap.add_argument("--seeds", default="1,2,3,4")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--points-per-second", type=float, default=20000.0)
    ap.add_argument("--until", default="joint")
    ap.add_argument("--tag", default="default", help="name of this configuration's output folders")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override (dotted key, YAML value; repeatable)")
    ap.add_argument("--json")
    args = ap.parse_args()
    work = Path(args.work)
    rows = []
    for platform in [p for p in args.platforms.split(",") if p]:
        for seed in [int(s) for s in args.seeds.split(",") if s]:
            ds = work / "ds" / f"{platform}_s{seed}"
            if not (ds / "truth" / "calibration.yaml").exists():
                shutil.rmtree(ds, ignore_errors=True)
                simulate_run(platform, seed, "random", args.duration, args.points_per_second, ds)
            out = work / args.tag / f"{platform}_s{seed}"
            if not (out / "report.json").exists():
                shutil.rmtree(out, ignore_errors=True)
                out.parent.mkdir(parents=True, exist_ok=True)
                cfg = _override(ds / "config.yaml", out.parent / f"{platform}_s{seed}.yaml", args.set)
                rc, _, _ = process_run(ds, out, args.until, config=cfg)
                (out.parent / f"{platform}_s{seed}.rc").write_text(str(rc))
            rc = int((out.parent / f"{platform}_s{seed}.rc").read_text())
            row: dict[str, Any] = {"platform": platform, "seed": seed, "exit": rc}
            row.update(evaluate_run(out, ds / "truth"))
            report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
            row["z"] = {}
            for step in ("gnss_imu", "joint"):
                if isinstance(report.get(step), dict) and "calibration" in report[step]:
                    zs = calibration_z(report[step]["calibration"], ds / "truth")
                    zs.update(trajectory_z(out, step, ds / "truth"))
                    row["z"][step] = {k: v.tolist() for k, v in zs.items()}
            rows.append(row)
            zj = row["z"].get("joint") or row["z"].get("gnss_imu") or {}
            worst = max(((float(np.nanmax(np.abs(v))), k) for k, v in zj.items()
                         if k in GROUPS and np.any(np.isfinite(v))), default=(float("nan"), "-"))
            pos, head = row.get("position_3d_rmse_m"), row.get("heading_rmse_deg")
            print(f"{platform:<5}{seed:>3} exit {rc}  pos {1e3 * pos if pos else float('nan'):6.1f} mm  heading "
                  f"{head if head else float('nan'):.4f} deg  max|z| {worst[0]:5.1f} ({worst[1]})  "
                  f"{row.get('verdict', '-')}", flush=True)
    print(f"\nRMS(z) over {len(rows)} runs (pooled components; max |z| in brackets):")
    for step in ("gnss_imu", "joint"):
        print(f"  {step}")
        for key in (*GROUPS, "position_enu", "attitude_enu"):
            vals = [np.asarray(r["z"][step][key], float) for r in rows if step in r["z"] and key in r["z"][step]]
            if not vals:
                continue
            if key.endswith("_enu"):  # per-run RMS per axis -> RMS over the runs per axis
                rms = np.sqrt(np.nanmean(np.square(np.stack(vals)), axis=0))
                print(f"    {key:<14}" + " / ".join(f"{x:.2f}" for x in rms))
            else:
                a = np.concatenate([v.ravel() for v in vals])
                print(f"    {key:<14}{np.sqrt(np.nanmean(a**2)):.2f}  [{np.nanmax(np.abs(a)):.1f}]")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
