"""Seed sweep: the workflow on randomized simulated runs against their truth, per seed and platform.

    .venv/bin/python bench/bench_seeds.py [--platforms car,automotive] [--seeds 1,2,3]
        [--duration car=30,automotive=60] [--until car=joint,automotive=gnss_imu]
        [--variant random] [--no-nominal] [--points-per-second 20000] [--out DIR] [--json FILE]
        [--sim KEY=VALUE ...]   (SimSettings overrides of the randomized runs, e.g. noise_factor=1)
        [--reuse]               (runs already in DIR are evaluated again, not simulated / processed)

For every platform and seed: ``simulate`` (``--variant``, default random: mounts incl. 90 deg
scanner axis permutations, lever arms, IMU delay / scale / biases, noise level and GNSS error
model drawn from the seed; the config stays the nominal one) -> ``kls-fusion process`` (up to
``joint`` with a scanner, ``gnss_imu`` for the automotive platform) -> the final trajectory
against the truth (:func:`kls_fusion.evaluation.evaluate.evaluate_trajectory`).  The same seed is
also run in the nominal variant (unless ``--no-nominal``) for the ratios.

Printed per run: what the variant drew (IMU noise factor, GNSS model, nominal boresight, true
IMU delay), the process exit status (and its last message when it failed), the position RMSE
(3D), the RMSE about the GNSS datum (the floor no estimator gets below), the heading RMSE, and
each calibration parameter's error over its reported 1-sigma (|z|; the boresight error as the
rotation vector log(M_true^T M_est) in scanner axes); then the random / nominal ratios of the
three trajectory figures.  |z| > 3 is marked ``!``: the reported sigma does not cover the error.
Defaults are short runs (30 s with a scanner, 60 s automotive) to fit a shared machine.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from seed_runs import calibration_z, evaluate_run, process_run, simulate_run  # noqa: E402

DEFAULT_DURATION = {"car": 30.0, "bike": 30.0, "foot": 30.0, "automotive": 60.0}
DEFAULT_UNTIL = {"car": "joint", "bike": "joint", "foot": "joint", "automotive": "gnss_imu"}


def _per_platform(text: str | None, default: dict[str, Any], cast: Any) -> dict[str, Any]:
    out = dict(default)
    for item in (text or "").split(","):
        if item.strip():
            key, _, value = item.partition("=")
            if not value:  # one value for every platform
                out = {k: cast(key) for k in out}
            else:
                out[key.strip()] = cast(value)
    return out


def load_calibration_z(out: Path, truth_dir: Path) -> dict[str, list[float]]:
    """:func:`seed_runs.calibration_z` of the final step's full calibration (report.json; calibration.yaml
    leaves the bias knots out), or of calibration.yaml."""
    import yaml

    path, rep = out / "calibration.yaml", out / "report.json"
    if not path.exists():
        return {}
    est = yaml.safe_load(path.read_text())
    if rep.exists():
        report = json.loads(rep.read_text())
        steps = [k for k in report if k.startswith("joint") and isinstance(report[k], dict)
                 and "calibration" in report[k]] or [k for k in ("gnss_imu",) if k in report]
        if steps:
            est = report[steps[-1]]["calibration"]
    return {k: v.tolist() for k, v in calibration_z(est, truth_dir).items()}


def _fmt_z(z: list[float] | None) -> str:
    if not z:
        return "-"
    a = np.abs(np.asarray(z, dtype=float))
    m = float(np.nanmax(a)) if np.any(np.isfinite(a)) else math.nan
    return f"{m:.1f}{'!' if m > 3 else ''}"


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or b is None or not b else f"{a / b:.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platforms", default="car,bike,foot,automotive", help="comma list of car, bike, foot, automotive")
    parser.add_argument("--seeds", default="1,2,3", help="comma list of seeds")
    parser.add_argument("--duration", default=None, help="s, one value or platform=value,...")
    parser.add_argument("--until", default=None, help="last step, one value or platform=step,...")
    parser.add_argument("--variant", default="random", choices=("random", "random-tilt"))
    parser.add_argument("--no-nominal", action="store_true", help="skip the nominal runs (no ratios)")
    parser.add_argument("--points-per-second", type=float, default=20000.0)
    parser.add_argument("--out", default="/tmp/kls_bench_seeds", help="working folder (datasets, outputs, logs)")
    parser.add_argument("--json", help="write every row to this file")
    parser.add_argument("--reuse", action="store_true",
                        help="re-evaluate the runs already in --out (their saved row) instead of running them")
    parser.add_argument("--sim", action="append", default=[], metavar="KEY=VALUE",
                        help="SimSettings override of the randomized runs (YAML value; repeatable), "
                             "e.g. noise_factor=1, gnss_model=rtk, boresight_nominal_deg=[0,0,0], imu_delay_s=0.003")
    args = parser.parse_args()
    import yaml

    overrides: dict[str, Any] = {}
    for item in args.sim:
        key, _, value = item.partition("=")
        v = yaml.safe_load(value)
        overrides[key.strip()] = tuple(v) if isinstance(v, list) else v

    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    durations = _per_platform(args.duration, DEFAULT_DURATION, float)
    untils = _per_platform(args.until, DEFAULT_UNTIL, str)
    variants = [args.variant] + ([] if args.no_nominal else ["nominal"])
    work = Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    header = (f"{'platform':<11}{'seed':>4} {'variant':<8}{'noise':>6} {'gnss':<13}{'boresight':<17}{'delay':>6}"
              f"{'rc':>4}{'pos mm':>9}{'datum mm':>9}{'head deg':>9}  |z| max: delay gscale ascale l_gnss gbias abias l_scan"
              "   bore"
              "  verdict")
    print(header, flush=True)
    for platform in platforms:
        for seed in seeds:
            for variant in variants:
                tag = f"{platform}_s{seed}_{variant}"
                ds, out, saved = work / f"{tag}_ds", work / f"{tag}_out", work / f"{tag}_row.json"
                if args.reuse and saved.exists():
                    row = json.loads(saved.read_text())
                    rc, reason = row["exit_status"], row["reason"]
                else:
                    if ds.exists() or out.exists():
                        import shutil

                        shutil.rmtree(ds, ignore_errors=True)
                        shutil.rmtree(out, ignore_errors=True)
                    row = {"platform": platform, "seed": seed, "variant": variant,
                           "duration_s": durations[platform], "until": untils[platform]}
                    row.update(simulate_run(platform, seed, variant, durations[platform], args.points_per_second, ds,
                                            overrides if variant != "nominal" else None))
                    row["overrides"] = overrides if variant != "nominal" else {}
                    rc, reason, wall = process_run(ds, out, untils[platform])
                    row.update(exit_status=rc, reason=reason if rc else "", process_wall_s=wall)
                    saved.write_text(json.dumps(row, default=float))
                row.update(evaluate_run(out, ds / "truth"))
                row["z"] = load_calibration_z(out, ds / "truth")
                rows.append(row)
                z = row["z"]
                bore = ",".join(f"{a:g}" for a in row["boresight_nominal_deg"])
                pos, dat, head = (row.get(k) for k in ("position_3d_rmse_m", "about_datum_3d_rmse_m", "heading_rmse_deg"))
                print(f"{platform:<11}{seed:>4} {variant:<8}{row['noise_factor']:>6.1f} {row['gnss_model']:<13}"
                      f"{bore:<17}{1e3 * row['imu_delay_s']:>6.1f}{rc:>4}"
                      f"{'-' if pos is None else f'{1e3 * pos:.1f}':>9}{'-' if dat is None else f'{1e3 * dat:.1f}':>9}"
                      f"{'-' if head is None else f'{head:.4f}':>9}  "
                      + " ".join(f"{_fmt_z(z.get(k)):>6}" for k in ("imu_delay", "gyro_scale", "accel_scale", "l_gnss",
                                                                   "gyro_bias", "accel_bias", "l_scanner", "boresight"))
                      + f"  {row.get('verdict') or '-'}" + (f"  [{reason[:90]}]" if rc else ""), flush=True)
    if not args.no_nominal:
        print("\nrandom / nominal (same platform and seed): position, about datum, heading")
        for r in rows:
            if r["variant"] == "nominal":
                continue
            n = next((x for x in rows if x["variant"] == "nominal" and x["platform"] == r["platform"]
                      and x["seed"] == r["seed"]), None)
            if n is None:
                continue
            print(f"  {r['platform']:<11}{r['seed']:>4}  "
                  + "  ".join(_ratio(r.get(k), n.get(k)) for k in ("position_3d_rmse_m", "about_datum_3d_rmse_m",
                                                                    "heading_rmse_deg")))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
