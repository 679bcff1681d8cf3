"""Plane-feature extraction throughput on a synthetic half-rotation segment (street scene).

    .venv/bin/python bench/bench_features.py [--points-per-line 2000] [--line-rate 150] [--repeat 3]

The scene and scanner are the LiDAR tests' (kls_fusion/sim/lidar_synth.py): road, 12 cm curb,
sidewalk, facade, wall, a 0.6 m pillar, a tree volume and a see-through fence.  Prints points
per second of ``extract_features`` (georeference + detection + scanner-frame features) and
of the detection alone, and what was found.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kls_fusion.config import Config  # noqa: E402
from kls_fusion.geometry.pose_interpolation import PoseInterpolator  # noqa: E402
from kls_fusion.lidar.features import detect_planes, extract_features  # noqa: E402
from kls_fusion.lidar.georeference import georeference  # noqa: E402
from kls_fusion.sim import lidar_synth as ls  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points-per-line", type=int, default=2000)
    ap.add_argument("--line-rate", type=float, default=150.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = Config().lidar
    motion = ls.Motion()
    scan, hit, names = ls.scan(motion, 0.0, 1.2, line_rate=args.line_rate, points_per_line=args.points_per_line)
    traj = PoseInterpolator(motion.samples(-0.5, 2.0, 1000.0))
    xm = georeference(scan.t_ns, scan.xyz, traj, ls.MOUNT)
    best_e = best_d = np.inf
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        feats, planes = extract_features(scan, traj, ls.MOUNT, cfg)
        best_e = min(best_e, time.perf_counter() - t0)
        t0 = time.perf_counter()
        detect_planes(xm, scan.t_ns, cfg)
        best_d = min(best_d, time.perf_counter() - t0)
    n = len(scan)
    print(f"segment: {n} points, 1.2 s half rotation")
    print(f"extract_features: {n / best_e / 1e6:5.2f} Mpoints/s ({best_e * 1e3:.0f} ms), {len(feats)} features")
    print(f"detect_planes:    {n / best_d / 1e6:5.2f} Mpoints/s ({best_d * 1e3:.0f} ms)")
    sizes, counts = np.unique(feats.cell_size, return_counts=True)
    print("features per cell size: " + ", ".join(f"{s:g} m: {c}" for s, c in zip(sizes, counts)))
    maj, _ = ls.majority(hit, planes.labels, len(feats), len(names))
    for k, name in enumerate(names):
        pts = hit == k
        if pts.any():
            print(f"  {name:12s} points {int(pts.sum()):7d}  used {np.mean(planes.labels[pts] >= 0):4.2f}  "
                  f"features {int(np.sum(maj == k)):4d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
