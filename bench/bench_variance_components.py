"""Step 3 started from misstated sigmas, with and without variance-component estimation, on the
analytic GNSS/IMU truth of kls_fusion/sim/gnss_imu_truth.py (8 s, 400 Hz, seed 0).

    .venv/bin/python bench/bench_variance_components.py [--knots 0] [--cases "30 1" "1 0.0333" ...]

A case "k_imu k_gnss" configures the IMU noise densities k_imu times and the GNSS sigmas k_gnss
times the truth.  Prints, with solver.variance_components off and on, the position RMSE per axis
(mm), the rotation RMSE about map E/N/U (mdeg) and the estimated sigma factors.  ``--knots``:
solver.knot_spacing_s (0 = the IMU period, the default; 0.01 leaves the IMU rows redundancy).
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--knots", type=float, default=0.0)
    ap.add_argument("--cases", nargs="+", default=CASES)
    args = ap.parse_args()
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
