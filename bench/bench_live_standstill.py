"""Live drift at standstill: the live engine replayed over a simulated run with stops, the GNSS
removed while the vehicle stands, without and with the zero-velocity factor (``standstill.enabled``).

    .venv/bin/python -m kls_fusion simulate --platform car --duration 150 --stops 2 --stop-s 20 --seed 1 --out DIR
    .venv/bin/python bench/bench_live_standstill.py DIR [--config FILE]

Per stop: the GNSS fixes from 1 s after the stop's start to its end are dropped (an outage at a
traffic light); the figure is the drift of the live imu position against the truth over the
outage (|error(end) - error(start)|, in cm per minute) and the largest error during it, and the
drift from 3 s after the outage's start (once the live test has seen min_duration_s at rest).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NS = 1_000_000_000


def main() -> int:
    import yaml

    from kls_fusion.config import load_config, replace
    from kls_fusion.io.sensor_data import load_sensor_data
    from kls_fusion.io.tum import read_tum
    from kls_fusion.live.engine import LiveEngine
    from kls_fusion.live.feed import run_engine

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--config", type=Path, default=None, help="default DIR/config.yaml")
    ap.add_argument("--stop-s", type=float, default=20.0)
    args = ap.parse_args()
    cfg = load_config(args.config or args.dir / "config.yaml")
    cfg = replace(cfg, topics={"points": ""})
    data = load_sensor_data(args.dir / "bag", cfg, points=False)
    truth_cal = yaml.safe_load((args.dir / "truth" / "calibration.yaml").read_text())
    settings = yaml.safe_load((args.dir / "truth" / "settings.yaml").read_text())
    start = int(settings.get("start_time_ns", data.imu.t_ns[0]))
    stops = [float(s) for s in truth_cal["trajectory"]["stops_s"]]
    truth = read_tum(args.dir / "truth" / "trajectory.tum")
    gnss = data.gnss
    keep = np.ones(len(gnss), bool)
    windows = []
    for s in stops:
        a, b = start + int((s + 1.0) * NS), start + int((s + args.stop_s - 1.0) * NS)
        keep &= ~((gnss.t_ns >= a) & (gnss.t_ns <= b))
        windows.append((a, b))
    gnss = gnss.select(keep)
    print(f"{args.dir}: {len(stops)} stops at {stops} s, GNSS out over each ({len(keep) - keep.sum()} fixes dropped)")
    print(f"{'standstill':>10} {'stop':>5} {'drift cm/min':>13} {'max err cm':>11} {'from +3 s cm/min':>17} "
          f"{'zupt factors':>13}")
    for enabled in (False, True):
        eng = LiveEngine(replace(cfg, standstill={"enabled": enabled}), auto_update=False)
        res = run_engine(eng, data.imu, gnss, data.frame_angles, gnss_latency_ns=50_000_000)
        t = res.poses.t_ns
        p_true = np.column_stack([np.interp((t - start) / NS, (truth.t_ns - start) / NS, truth.p[:, k]) for k in range(3)])
        err = res.poses.p - p_true
        def drift(a: int, b: int) -> tuple[float, float]:
            i0, i1 = np.searchsorted(t, [a, b])
            i1 = min(int(i1), len(t) - 1)
            worst = float(np.linalg.norm(err[i0:i1 + 1] - err[i0], axis=1).max())
            return float(np.linalg.norm(err[i1] - err[i0]) / ((t[i1] - t[i0]) / NS / 60.0)), worst

        for k, (a, b) in enumerate(windows):
            whole, worst = drift(a, b)
            late, _ = drift(a + 3 * NS, b)
            print(f"{'on' if enabled else 'off':>10} {k + 1:>5} {100 * whole:13.2f} {100 * worst:11.2f} {100 * late:17.2f} "
                  f"{res.health.get('zupt_factors', 0):13d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
