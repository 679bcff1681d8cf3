"""Ground control on the 60 s car demo: cloud and position accuracy without and with control surfaces, and
the check surfaces against the control, per seed.

    .venv/bin/python bench/bench_control.py [--seeds 1 2] [--duration 60] [--out DIR] [--reuse]

Runs ``kls-fusion demo --control --seed N --out DIR/seedN`` for every seed (``--reuse``: reads the
``demo.json`` of earlier runs instead) and prints per seed the true-surface planar RMSE 5/95 of the cloud
and the position RMSE without -> with control, the RMS over surfaces of the per-surface mean distance of
the control and the check surfaces, and their ratio.  One demo takes 10-25 min on the 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _row(summary: dict[str, object], seed: int) -> str:
    rows = summary["rows"]
    assert isinstance(rows, list)
    by = {str(r["name"]): r for r in rows}
    plain, ctrl = by["GNSS/IMU/LiDAR (final)"], by["GNSS/IMU/LiDAR + control"]
    control = summary.get("control")
    total = control.get("report", {}).get("total", {}) if isinstance(control, dict) else {}

    def mm(x: object) -> str:
        return f"{1e3 * x:6.1f}" if isinstance(x, (int, float)) else f"{'n/a':>6}"

    ratio = total.get("check_over_control")
    return (f"{seed:>4} | {plain['true_surface_planar_rmse_5_95_cm']:6.2f} -> {ctrl['true_surface_planar_rmse_5_95_cm']:6.2f} | "
            f"{plain['position_rmse_cm']:6.2f} -> {ctrl['position_rmse_cm']:6.2f} | "
            f"{total.get('control_surfaces_used', 0)}/{total.get('control_surfaces', 0):<3}  {mm(total.get('control_mean_rms_m'))} | "
            f"{total.get('check_surfaces_matched', 0)}/{total.get('check_surfaces', 0):<3}  {mm(total.get('check_mean_rms_m'))} | "
            + (f"{ratio:7.2f}" if isinstance(ratio, (int, float)) else f"{'n/a':>7}"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--out", default="bench_control")
    parser.add_argument("--reuse", action="store_true", help="read DIR/seedN/demo.json of earlier runs")
    args = parser.parse_args()
    out = Path(args.out)
    lines = [f"{'seed':>4} | {'true surface [cm]':>16} | {'position [cm]':>16} | {'control [mm]':>12} | "
             f"{'check [mm]':>12} | {'check /':>7}",
             f"{'':>4} | {'without -> with':>16} | {'without -> with':>16} | {'used   mean':>12} | "
             f"{'seen   mean':>12} | {'control':>7}"]
    for seed in args.seeds:
        d = out / f"seed{seed}"
        if not args.reuse:
            subprocess.run([sys.executable, "-m", "kls_fusion", "demo", "--duration", str(args.duration), "--control",
                            "--seed", str(seed), "--out", str(d), "--overwrite"], check=True, cwd=ROOT)
        lines.append(_row(json.loads((d / "demo.json").read_text()), seed))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
