"""Campaign on Dask: 4 overlapping simulated runs (car, bike, foot, a second car with its own GNSS
error realisation) processed by ``kls-fusion campaign`` on 2 local workers and adjusted together.

    .venv/bin/python bench/bench_campaign.py --data /tmp/campaign [--duration 20] [--rerun]

1. Simulates the runs once into DATA/<run> (one scene, scene seed 1; 100k points/s; the second
   car has another seed, so another GNSS error draw, with a 600 s correlation time: a near
   constant datum offset over the run) and writes DATA/campaign.yaml.
2. ``kls-fusion campaign DATA/campaign.yaml --workers 2`` into DATA/out (kept; ``--rerun``
   replaces it): the inter-run discrepancy on shared planes before / after per run pair, and the
   campaign's wall time.
   Against the simulator's truth: each run's mean trajectory position error (its datum) before and
   after the correction, and the differences per run pair.
3. Each run alone, ``kls-fusion process`` into DATA/single/<run> (kept unless ``--rerun``): the sum
   of the single-run wall times, against the campaign's.
4. A projection for 100 runs on 8, 32 and 128 workers from the measured task times: 100 run tasks
   drawn cyclically from the 4 measured single-run times, longest first onto the earliest free
   worker (list scheduling; the per-segment sub-tasks of a run are not counted, so the projection
   is an upper bound), plus the campaign's own adjustment and tiling time scaled by 100 / 4.

On a shared machine the wall times carry the other load; the script prints the load average.
"""
from __future__ import annotations

import argparse
import heapq
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

RUNS = (("car", "car", 1, None), ("bike", "bike", 1, None), ("foot", "foot", 1, None), ("car_b", "car", 2, 600.0))


def simulate_runs(data: Path, duration: float) -> None:
    from kls_fusion.sim.dataset import SimSettings, simulate

    for name, platform, seed, tau in RUNS:
        if (data / name / "config.yaml").exists():
            continue
        simulate(SimSettings(platform=platform, duration=duration, seed=seed, scene_seed=1, gnss_tau_s=tau,
                             points_per_second=100_000.0, reference_cloud=False), data / name)
    lines = ["campaign:", "  output: out", "  tiling: {tile_size_m: 50}", "runs:"]
    lines += [f"  - {{name: {n}, bag: {n}/bag, config: {n}/config.yaml}}" for n, *_ in RUNS]
    (data / "campaign.yaml").write_text("\n".join(lines) + "\n")


def _run(cmd: list[str], log: Path) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        subprocess.run(cmd, check=True, stdout=fh, stderr=subprocess.STDOUT)
    return time.perf_counter() - t0


def campaign(data: Path, rerun: bool) -> dict[str, object]:
    report = data / "out" / "campaign.json"
    if rerun or not report.exists():
        if (data / "out").exists():
            shutil.rmtree(data / "out")
        _run([sys.executable, "-m", "kls_fusion", "campaign", str(data / "campaign.yaml"), "--workers", "2"],
             data / "campaign.log")
    out: dict[str, object] = json.loads(report.read_text())
    return out


def single_runs(data: Path, rerun: bool) -> dict[str, float]:
    times: dict[str, float] = {}
    for name, *_ in RUNS:
        out = data / "single" / name
        report = out / "report.json"
        done = report.exists() and json.loads(report.read_text()).get("run", {}).get("status") == "complete"
        if rerun or not done:
            if out.exists():
                shutil.rmtree(out)
            out.parent.mkdir(exist_ok=True)
            _run([sys.executable, "-m", "kls_fusion", "process", str(data / name / "bag"), "--config",
                  str(data / name / "config.yaml"), "--out", str(out)], data / "single" / f"{name}.log")
        times[name] = float(json.loads(report.read_text())["timings_s"]["total"])
    return times


def truth_datum(data: Path) -> dict[str, tuple[list[float], list[float]]]:
    """Per run: its trajectory's mean position error against the simulator's truth (m, ENU),
    before (OUT/runs/<run>/trajectory.tum) and after the campaign correction (OUT/trajectories/)."""
    import numpy as np

    from kls_fusion.io.tum import read_tum

    out: dict[str, tuple[list[float], list[float]]] = {}
    for name, *_ in RUNS:
        after_path = data / "out" / "trajectories" / f"{name}.tum"
        if not after_path.exists():
            continue
        truth = read_tum(data / name / "truth" / "trajectory.tum")
        errs = []
        for path in (data / "out" / "runs" / name / "trajectory.tum", after_path):
            est = read_tum(path)
            p = np.stack([np.interp(est.t_ns, truth.t_ns, truth.p[:, j]) for j in range(3)], axis=1)
            errs.append([float(v) for v in np.mean(est.p - p, axis=0)])
        out[name] = (errs[0], errs[1])
    return out


def makespan(task_s: list[float], workers: int) -> float:
    """Longest-first list scheduling of ``task_s`` on ``workers``: the finish time of the last task."""
    free = [0.0] * workers
    for t in sorted(task_s, reverse=True):
        heapq.heappush(free, heapq.heappop(free) + t)
    return max(free)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rerun", action="store_true", help="replace the kept campaign and single-run outputs")
    args = ap.parse_args()
    args.data.mkdir(parents=True, exist_ok=True)
    simulate_runs(args.data, args.duration)
    rep = campaign(args.data, args.rerun)
    single = single_runs(args.data, args.rerun)
    adj = rep["adjustment"]
    assert isinstance(adj, dict)
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; runs of {args.duration:.0f} s")
    print("\ninter-run discrepancy on shared planes (mm): RMS and median |d| over the planes two runs share")
    print(f"{'runs':<16} {'planes':>7} {'RMS before':>11} {'RMS after':>10} {'median before':>14} {'median after':>13}")
    for p in adj.get("pairs", []):
        print(f"{' / '.join(p['runs']):<16} {p['shared_planes']:>7} {p['rms_before_mm']:>11.2f} {p['rms_after_mm']:>10.2f}"
              f" {p['median_before_mm']:>14.2f} {p['median_after_mm']:>13.2f}")
    rms = adj.get("discrepancy_rms_mm", {})
    print(f"{'all pairs':<16} {adj.get('shared_planes', 0):>7} {rms.get('before', float('nan')):>8.2f} "
          f"{rms.get('after', float('nan')):>8.2f}")
    datum = truth_datum(args.data)
    names = list(datum)
    print("\ntrajectory datum against the truth: mean position error (mm, E N U) and |difference| per run pair")
    for name in names:
        b, a = datum[name]
        print(f"  {name:<8} before {' '.join(f'{1e3 * v:6.1f}' for v in b)}   after {' '.join(f'{1e3 * v:6.1f}' for v in a)}")
    for k, label in ((0, "before"), (1, "after")):
        diffs = [sum((x - y) ** 2 for x, y in zip(datum[p][k], datum[q][k])) ** 0.5
                 for i, p in enumerate(names) for q in names[i + 1:]]
        if diffs:
            rms_d = (sum(d * d for d in diffs) / len(diffs)) ** 0.5
            print(f"  pair differences {label}: {' '.join(f'{1e3 * d:.1f}' for d in diffs)} mm, RMS {1e3 * rms_d:.1f} mm")
    for r in rep["runs"]:  # type: ignore[union-attr]
        c = r.get("correction", {})
        print(f"  {r['name']:<8} quality {r['quality']}, offset {c.get('offset_m')} m, rotation {c.get('rotation_deg')} deg")
    timings = rep["timings_s"]
    assert isinstance(timings, dict)
    wall = float(timings["total"])
    total_single = sum(single.values())
    print(f"\nwall time: campaign on 2 workers {wall:.0f} s; single runs {', '.join(f'{k} {v:.0f}' for k, v in single.items())}"
          f" = {total_single:.0f} s; ratio {wall / total_single:.2f}")
    post = wall - float(timings["runs"])
    print("\nprojected wall time for 100 runs (run tasks from the single-run times; adjustment + tiles x 25)")
    print(f"{'workers':>8} {'wall (min)':>11}")
    tasks = [list(single.values())[i % len(single)] for i in range(100)]
    for w in (8, 32, 128):
        print(f"{w:>8} {(makespan(tasks, w) + post * 100 / len(single)) / 60:>11.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
