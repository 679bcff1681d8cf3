"""Georeferencing throughput (eq. 2.6 per point) on a 1 kHz trajectory.

    .venv/bin/python bench/bench_georeference.py [--points 5000000] [--workers 2]

Prints Mpoints/s of scanner -> map and of the inverse, and the interpolation error of the
1 kHz grid against the continuous trajectory it was sampled from.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kls_fusion.geometry import so3  # noqa: E402
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.lidar.georeference import ScannerMount, georeference, to_scanner  # noqa: E402
from kls_fusion.types import PoseSamples  # noqa: E402

T0 = 1_700_000_000_000_000_000


def trajectory(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Head turning at 150 deg/s with reversals every 15 s (cosine-shaped), platform at 10 m/s."""
    yaw = 2.618 * 15.0 / np.pi * np.sin(np.pi * t / 15.0)
    phi = np.stack([0.02 * np.sin(1.3 * t), 0.015 * np.sin(0.9 * t), yaw], axis=-1)
    R = so3.exp(phi[..., 2:3] * np.array([0.0, 0.0, 1.0])) @ so3.exp(phi * np.array([1.0, 1.0, 0.0]))
    p = np.stack([10.0 * t, 2.0 * np.sin(0.1 * t), 0.1 * np.sin(0.5 * t)], axis=-1)
    return R, p


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--duration", type=float, default=60.0, help="trajectory length, s")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    n = int(args.duration * 1000) + 1
    t_ns = T0 + np.arange(n, dtype=np.int64) * 1_000_000
    R, p = trajectory((t_ns - T0) * 1e-9)
    traj = PoseInterpolator(PoseSamples(t_ns, p, so3.matrix_to_quat(R)), workers=args.workers)
    mount = ScannerMount(so3.exp(np.array([0.002, -0.001, 0.003])), np.array([0.05, 0.0, 0.12]))
    rng = np.random.default_rng(0)
    tp = np.sort(rng.integers(t_ns[0], t_ns[-1], args.points)).astype(np.int64)
    x = rng.normal(size=(args.points, 3)) * 20.0
    georeference(tp[:100_000], x[:100_000], traj, mount)  # warm up
    best_f = best_i = np.inf
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        xm = georeference(tp, x, traj, mount)
        best_f = min(best_f, time.perf_counter() - t0)
        t0 = time.perf_counter()
        xs = to_scanner(tp, xm, traj, mount)
        best_i = min(best_i, time.perf_counter() - t0)
    print(f"points: {args.points}, grid: {n} poses at 1 kHz, workers: {args.workers}")
    print(f"georeference  scanner -> map: {args.points / best_f / 1e6:6.2f} Mpoints/s")
    print(f"inverse       map -> scanner: {args.points / best_i / 1e6:6.2f} Mpoints/s")
    print(f"round trip max error: {np.abs(xs - x).max():.2e} m")
    k = rng.integers(0, args.points, 200_000)
    Rt, pt = trajectory((tp[k] - T0) * 1e-9)
    Ri, pi_ = traj.pose_at(tp[k])
    rot = np.linalg.norm(so3.log(np.swapaxes(Rt, 1, 2) @ Ri), axis=1)
    print(f"1 kHz interpolation vs continuous: rotation max {rot.max():.2e} rad, "
          f"position max {np.linalg.norm(pi_ - pt, axis=1).max():.2e} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
