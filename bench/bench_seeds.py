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
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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


def process_run(ds: Path, out: Path, until: str) -> tuple[int, str, float]:
    """``kls-fusion process`` as a user runs it: (exit status, last stderr line, wall s)."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "kls_fusion", "process", str(ds / "bag"), "--config", str(ds / "config.yaml"),
           "--out", str(out), "--until", until]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and not ln.startswith("[")]
    return proc.returncode, (lines[-1] if lines else ""), time.perf_counter() - t0


def _z(est: Any, sig: Any, true: Any, scale: float = 1.0) -> list[float] | None:
    if est is None or sig is None:
        return None
    e, s, t = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (est, sig, true))
    return ((e * scale - t) / np.where(s > 0, s * scale, np.nan)).ravel().tolist()


def calibration_z(out: Path, truth_dir: Path) -> dict[str, list[float] | None]:
    """Each estimated calibration parameter's (estimate - truth) / reported sigma."""
    import yaml

    from kls_fusion.geometry.so3 import euler_zyx_to_matrix, log

    path, rep = out / "calibration.yaml", out / "report.json"
    if not path.exists():
        return {}
    est = yaml.safe_load(path.read_text())
    if rep.exists():  # the final step's full calibration (calibration.yaml leaves the bias knots out)
        report = json.loads(rep.read_text())
        steps = [k for k in report if k.startswith("joint") and isinstance(report[k], dict)
                 and "calibration" in report[k]] or [k for k in ("gnss_imu",) if k in report]
        if steps:
            est = report[steps[-1]]["calibration"]
    tru = yaml.safe_load((truth_dir / "calibration.yaml").read_text())
    ti, te = tru["imu"], tru["extrinsics"]
    z = {
        "imu_delay": _z(est.get("imu_delay_s"), est.get("imu_delay_sigma_s"), ti["delay_s"]),
        "gyro_scale": _z(est.get("gyro_scale_ppm"), est.get("gyro_scale_sigma_ppm"), ti["gyro_scale_ppm"]),
        "accel_scale": _z(est.get("accel_scale_ppm"), est.get("accel_scale_sigma_ppm"), ti["accel_scale_ppm"]),
        "l_gnss": _z(est.get("l_gnss_m"), est.get("l_gnss_sigma_m"), te["l_gnss"]),
    }
    kt = est.get("bias_knot_times_s")
    if kt is not None and (truth_dir / "biases.npz").exists():
        # bias control points (Greville times, s after the run's start) against the true bias there
        b = np.load(truth_dir / "biases.npz")
        t = (b["t_ns"] - int(tru["start_time_ns"])) * 1e-9
        for name in ("gyro_bias", "accel_bias"):
            if est.get(name) is not None and est.get(f"{name}_sigma") is not None:
                true_b = np.stack([np.interp(kt, t, b[name][:, i]) for i in range(3)], axis=1)
                z[name] = _z(est[name], est[f"{name}_sigma"], true_b)
    if est.get("l_scanner_m") is not None:
        z["l_scanner"] = _z(est["l_scanner_m"], est.get("l_scanner_sigma_m"), te["l_scanner"])
    if est.get("boresight_rpy_deg") is not None and est.get("boresight_sigma_deg") is not None:
        M_est = euler_zyx_to_matrix(*np.radians(est["boresight_rpy_deg"]))
        err = np.degrees(log(np.asarray(te["M_scanner"]).T @ M_est))
        z["boresight"] = (err / np.asarray(est["boresight_sigma_deg"], dtype=float)).tolist()
    return z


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
                row["z"] = calibration_z(out, ds / "truth")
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
