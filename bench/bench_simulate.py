"""Benchmark of the simulator: a 60 s car dataset at the default density into a temp dir.

    .venv/bin/python bench/bench_simulate.py [--duration 60] [--platform car] [--points-per-second N] [--keep DIR]

Prints the generated points per second (returns), the wall time (total and per simulated
second), the bag size and the peak resident memory of the process.
"""
from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--platform", default="car", choices=("car", "bike", "foot"))
    parser.add_argument("--points-per-second", type=float, default=None, help="pulse rate (default: the simulator's)")
    parser.add_argument("--no-reference", action="store_true", help="skip the static reference scans")
    parser.add_argument("--keep", help="write into this folder instead of a temporary one")
    args = parser.parse_args()

    from kls_fusion.sim.dataset import SimSettings, simulate

    kwargs = {"platform": args.platform, "duration": args.duration, "reference_cloud": not args.no_reference}
    if args.points_per_second:
        kwargs["points_per_second"] = args.points_per_second
    settings = SimSettings(**kwargs)
    tmp = None
    if args.keep:
        out = Path(args.keep)
    else:
        tmp = tempfile.mkdtemp(prefix="kls_bench_sim_")
        out = Path(tmp) / "run"
    t0 = time.perf_counter()
    marks: list[tuple[float, float]] = []
    res = simulate(settings, out, progress=lambda f: marks.append((f, time.perf_counter())))
    wall = time.perf_counter() - t0
    bag_mb = sum(p.stat().st_size for p in res.bag_path.iterdir()) / 1e6
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t_bag = marks[-1][1] - t0 if marks else float("nan")
    print(f"platform {args.platform}, {res.duration_s:.0f} s simulated, pulse rate {settings.points_per_second:,.0f}/s")
    print(f"points generated: {res.n_points:,} ({res.points_per_second:,.0f} points/s, "
          f"{res.n_points / max(res.n_pulses, 1):.1%} of pulses return)")
    print(f"wall time: {wall:.1f} s total, {t_bag:.1f} s until the bag was complete "
          f"({t_bag / res.duration_s:.2f} s per simulated s); reference cloud {res.n_reference_points:,} points")
    print(f"bag size: {bag_mb:.0f} MB; peak RSS: {peak_mb:.0f} MB")
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
