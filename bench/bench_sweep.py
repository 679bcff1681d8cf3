"""Size sweep: wall time, CPU time, throughput and peak memory of every processing step
for simulated car runs of 1, 2, 4 and 7 minutes (and 30 with ``--long``).

    .venv/bin/python bench/bench_sweep.py --data /tmp/sweep [--minutes 1 2 4 7] [--long] [--keep-going]

Each run is simulated once (``kls-fusion simulate --platform car --duration S``) into
``DATA/car_<m>min`` and reused while its bag exists; it is processed into
``DATA/car_<m>min/out`` (replaced on every call) by ``kls-fusion process`` in a child
process.  The table has one row per run and step: the step's wall time (report.json
``timings_s``), its ratio to the acquisition time (< 1 is faster than real time),
points/s for the steps that handle points (georeference: the points written; features:
the points used for plane detection; cloud: the points written) and the peak resident
memory after the step (report.json ``memory_mb.peak_after_step``).  Per run it also prints
the bag size, the number of points, the peak of the largest worker process and the CPU
seconds of the whole process (its children included): on a shared machine the wall times
are inflated by the other load, the CPU seconds and the ratios between runs are not.
``--json FILE`` saves the rows.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
STEPS = ("load", "kalman", "gnss_imu", "georeference", "features", "joint", "cloud")


def _python() -> list[str]:
    return [sys.executable, "-m", "kls_fusion"]


def _bag_bytes(bag: Path) -> int:
    return sum(f.stat().st_size for f in bag.rglob("*") if f.is_file())


def simulate(folder: Path, minutes: float) -> None:
    """The car run of ``minutes`` into ``folder`` (kept while its bag is there)."""
    if (folder / "bag").is_dir() and (folder / "config.yaml").is_file() and any((folder / "bag").iterdir()):
        return
    if folder.exists():
        shutil.rmtree(folder)
    cmd = _python() + ["simulate", "--platform", "car", "--duration", f"{minutes * 60:g}", "--out", str(folder)]
    print(f"simulating {minutes:g} min: {' '.join(cmd[2:])}", flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def process(folder: Path, extra: list[str]) -> tuple[dict[str, Any], float, float]:
    """report.json, wall seconds and CPU seconds (user + system, children included) of one process run."""
    out = folder / "out"
    if out.exists():
        shutil.rmtree(out)
    cmd = _python() + ["process", str(folder / "bag"), "--config", str(folder / "config.yaml"),
                       "--out", str(out), "--accept-quality", *extra]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return json.loads((out / "report.json").read_text()), wall, cpu


def step_points(report: dict[str, Any], step: str) -> int | None:
    """The points a step handled (None for steps without points)."""
    clouds = report.get("cloud", {})
    if step == "georeference":
        return clouds.get("cloud_gnss_imu.laz", {}).get("points")
    if step == "cloud":
        return clouds.get("cloud.laz", {}).get("points")
    if step == "features":
        return report.get("features", {}).get("points_used")
    return None


def rows_of(minutes: float, report: dict[str, Any]) -> list[dict[str, Any]]:
    timings = report.get("timings_s", {})
    peaks = report.get("memory_mb", {}).get("peak_after_step", {})
    acq = minutes * 60.0
    rows = []
    for step in (*STEPS, "total"):
        if step not in timings:
            continue
        sec = float(timings[step])
        pts = step_points(report, step)
        rows.append({"minutes": minutes, "step": step, "seconds": sec, "ratio": sec / acq,
                     "points": pts, "points_per_s": pts / sec if pts and sec > 0 else None,
                     "peak_mb": peaks.get(step, report.get("memory_mb", {}).get("peak") if step == "total" else None)})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="folder caching the simulated runs")
    ap.add_argument("--minutes", type=float, nargs="+", default=[1, 2, 4, 7])
    ap.add_argument("--long", action="store_true", help="add a 30 min run")
    ap.add_argument("--gnss-imu-cloud", action="store_true",
                    help="also time step 4 alone (cloud_gnss_imu.laz through the step-3 trajectory)")
    ap.add_argument("--json", type=Path, help="write the rows to this file")
    args = ap.parse_args()
    minutes = list(args.minutes) + ([30.0] if args.long and 30.0 not in args.minutes else [])
    extra = ["--gnss-imu-cloud"] if args.gnss_imu_cloud else []
    rows: list[dict[str, Any]] = []
    runs: list[str] = []
    for m in minutes:
        folder = args.data / f"car_{m:g}min"
        simulate(folder, m)
        print(f"processing {m:g} min ...", flush=True)
        report, wall, cpu = process(folder, extra)
        mem = report.get("memory_mb", {})
        pts = step_points(report, "cloud") or 0
        runs.append(f"{m:5g} min: bag {_bag_bytes(folder / 'bag') / 1e6:8.1f} MB, {pts / 1e6:7.2f} M points, "
                    f"wall {wall:7.1f} s, CPU {cpu:7.1f} s ({cpu / max(wall, 1e-9):.2f} cores busy), "
                    f"peak {mem.get('peak', 0):.0f} MB (largest worker {mem.get('peak_workers', 0):.0f} MB)")
        rows += rows_of(m, report)
    print(f"\n{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the end")
    print("\n".join(runs))
    print(f"\n{'run':>7} {'step':<13} {'wall s':>8} {'x acq.':>7} {'M points':>9} {'M points/s':>10} {'peak MB':>8}")
    for r in rows:
        pts = "" if r["points"] is None else f"{r['points'] / 1e6:.2f}"
        pps = "" if r["points_per_s"] is None else f"{r['points_per_s'] / 1e6:.2f}"
        peak = "" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"
        print(f"{r['minutes']:5g} m {r['step']:<13} {r['seconds']:8.1f} {r['ratio']:7.3f} {pts:>9} {pps:>10} {peak:>8}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
