"""Benchmark of the cloud evaluation and LAS/LAZ I/O on a synthetic planar scene.

    .venv/bin/python bench/bench_evaluate.py [--points 5000000] [--mesh-points 500000] [--tmp DIR]

Prints points/s of the accuracy method (reference planes, distances), of the precision
method, of the exact mesh distances, LAS/LAZ write and read rates, and the peak RSS.
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kls_fusion.evaluation.cloud_accuracy import (  # noqa: E402
    build_voxel_planes,
    evaluate_accuracy,
    evaluate_precision,
    format_accuracy_table,
)
from kls_fusion.evaluation.mesh_distance import MeshDistance  # noqa: E402
from kls_fusion.io.clouds import CloudCRS, read_cloud, write_cloud  # noqa: E402

E0 = np.array([690_000.0, 5_336_000.0, 500.0])  # UTM-like coordinates


def street(n: int, noise: float, rng: np.random.Generator, offset: float = 0.0) -> np.ndarray:
    """A 200 m x 24 m street: road (z = 0.125) and two 10 m facades at y = +-12.125 m (mid-voxel, as
    surfaces on voxel faces split their points over two voxels); ``offset`` m towards the street."""
    k = n // 2
    road = np.column_stack([rng.uniform(0, 200, k), rng.uniform(-12, 12, k), np.full(k, 0.125 + offset)])
    m = n - k
    side = np.where(rng.random(m) < 0.5, -1.0, 1.0)
    wall = np.column_stack([rng.uniform(0, 200, m), side * (12.125 - offset), rng.uniform(0.2, 10, m)])
    normal = np.zeros((n, 3))
    normal[:k, 2] = 1.0
    normal[k:, 1] = -side
    pts = np.concatenate([road, wall])
    return E0 + pts + rng.normal(0.0, noise, n)[:, None] * normal


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Timer:
    """Wall and CPU seconds of a block (the machine may be shared: CPU time is the fairer figure)."""

    def __enter__(self) -> Timer:
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c

    def rate(self, n: int) -> str:
        return (f"{n / self.wall / 1e6:5.2f} M points/s wall ({self.wall:5.2f} s), "
                f"{n / self.cpu / 1e6:5.2f} M/s CPU")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--mesh-points", type=int, default=500_000)
    ap.add_argument("--tmp", default=None, help="folder for the LAS/LAZ files (default: a temp dir)")
    args = ap.parse_args()
    n = args.points
    rng = np.random.default_rng(0)
    ref = street(n, 0.002, rng)
    cloud = street(n, 0.005, rng, offset=0.01)
    print(f"synthetic street: reference {n} points (2 mm noise), cloud {n} points (5 mm noise, +10 mm)")
    print(f"peak RSS after generating the data: {peak_rss_mb():.0f} MB")

    with Timer() as t_planes:
        planes = build_voxel_planes(ref)
    with Timer() as t_dist:
        res = evaluate_accuracy(cloud, planes)
    print(f"reference voxel planes ({len(planes)}): {t_planes.rate(n)}")
    print(f"accuracy distances + statistics:  {t_dist.rate(n)}")
    total_w, total_c = t_planes.wall + t_dist.wall, t_planes.cpu + t_dist.cpu
    print(f"accuracy method, total:           {n / total_w / 1e6:5.2f} M points/s wall, {n / total_c / 1e6:5.2f} M/s CPU"
          " (reference and cloud of equal size)")  # fmt: skip
    print(format_accuracy_table(res))
    with Timer() as t_prec:
        prec = evaluate_precision(cloud)
    print(f"precision method (own planes + distances): {t_prec.rate(n)}; SD 5-95 = "
          f"{prec.stats['5-95'].sd * 1e3:.2f} mm")  # fmt: skip
    print(f"peak RSS after evaluation: {peak_rss_mb():.0f} MB")

    # exact mesh distances: the same street as a mesh (road + facades, 10 m x 200 m walls are slivers)
    V = E0 + np.array([[0, -12, 0], [200, -12, 0], [200, 12, 0], [0, 12, 0],
                       [0, -12, 10], [200, -12, 10], [200, 12, 10], [0, 12, 10]], dtype=float)  # fmt: skip
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 5], [0, 5, 1], [3, 2, 6], [3, 6, 7]])
    md = MeshDistance(V, F)
    q = cloud[rng.choice(n, min(args.mesh_points, n), replace=False)]
    with Timer() as t_mesh:
        md.query(q)
    print(f"exact mesh distances ({md.n_slivers} of {len(F)} triangles slivers): {t_mesh.rate(len(q))}")

    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        t_ns = 1_718_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1000
        rot = (np.arange(n) // 100_000).astype(np.uint32)
        for suffix in (".las", ".laz"):
            path = Path(tmp) / f"cloud{suffix}"
            with Timer() as t_w:
                write_cloud(path, cloud, t_ns=t_ns, rotation_id=rot, crs=CloudCRS(epsg=25832))
            with Timer() as t_r:
                back = read_cloud(path)
            err = np.abs(back.xyz - cloud).max()
            print(f"{suffix[1:].upper()} write {t_w.rate(n)}; read {t_r.rate(n)}; "
                  f"{path.stat().st_size / n:.1f} B/point, max coordinate error {err * 1e3:.3f} mm")
            del back
    print(f"peak RSS: {peak_rss_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
