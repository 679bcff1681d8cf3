"""How honest the trajectory 1-sigma of steps 3 and 6 is, on a processed simulated run.

    .venv/bin/python bench/bench_sigma.py --dataset DIR --out OUT [--json FILE]

DIR: written by ``kls-fusion simulate`` (its truth/trajectory.tum); OUT: ``kls-fusion process``'s
output folder (its gnss_imu/ and joint/ step results).  Prints, per step, the median 1-sigma
of position and attitude, RMS(error / sigma) per axis (1 = honest), the run's mean rotation
error beside the claimed 1-sigma of that mean, and the covariance timings and sizes.
"""
from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    from kls_fusion.evaluation.trajectory_errors import sigma_consistency
    from kls_fusion.io.tum import read_tum

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--json")
    args = ap.parse_args()
    truth = read_tum(Path(args.dataset) / "truth" / "trajectory.tum")
    report = {}
    for step in ("gnss_imu", "joint"):
        path = Path(args.out) / step / "result.pkl"
        if not path.exists():
            continue
        with open(path, "rb") as fh:
            res = pickle.load(fh)
        spread = res.pose_spread
        if spread is None:
            print(f"{step}: no posterior samples (solver.pose_sigma.samples 0, or an older result)")
            continue
        c = sigma_consistency(res.poses(spread.t_ns), spread.position_sigma(), spread.attitude_sigma_deg(),
                              spread.mean_attitude_sigma_deg(), truth)
        info = {k: v for k, v in res.info.items() if k.startswith(("covariance", "pose_sigma")) or k == "n_unknowns"}
        c["timing"] = info
        c["samples"] = spread.n_samples
        report[step] = c
        mm = np.asarray(c["median_sigma_position_m"]) * 1e3
        print(f"{step}: {c['n']} epochs, {spread.n_samples} samples, {res.info.get('n_unknowns')} unknowns")
        print(f"  median 1-sigma E/N/U {mm[0]:.1f} / {mm[1]:.1f} / {mm[2]:.1f} mm, about E/N/U "
              + " / ".join(f"{x:.4f}" for x in c["median_sigma_attitude_deg"]) + " deg")
        print("  RMS(error / sigma) position E/N/U " + " / ".join(f"{x:.2f}" for x in c["rms_normalized_position_enu"])
              + ", attitude about E/N/U " + " / ".join(f"{x:.2f}" for x in c["rms_normalized_attitude_enu"]))
        print(f"  run-mean rotation about up (heading): error {c['mean_rotation_error_deg'][2]:.4f} deg, "
              f"claimed 1-sigma {c['mean_attitude_sigma_deg'][2]:.4f} deg")
        print("  covariance timing " + ", ".join(f"{k} {v:.1f}" for k, v in info.items() if k != "n_unknowns"))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
