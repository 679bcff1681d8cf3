"""Stop-and-go in the batch pipeline: the trajectories of steps 2, 3 and 6 and the final cloud of two
``kls-fusion process`` runs of one simulated dataset, without and with ``standstill.enabled``.

    .venv/bin/python -m kls_fusion simulate --platform car --duration 150 --stops 2 --stop-s 20 --seed 1 --out DIR
    .venv/bin/python -m kls_fusion process DIR/bag --config OFF.yaml --out OUT_OFF --truth DIR/truth
    .venv/bin/python -m kls_fusion process DIR/bag --config ON.yaml --out OUT_ON --truth DIR/truth
    .venv/bin/python bench/bench_standstill_batch.py DIR OUT_OFF OUT_ON [more runs]

Per run and step: the imu position RMSE against the truth (and about its mean, the GNSS datum
removed), and per stop (the truth's base below
1 mm/s, 0.5 s trimmed off each end) the spread of the position error (the norm of its range per
axis) and its drift (|error(end) - error(start)| per minute); then the report's cloud figures.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NS = 1_000_000_000
STEPS = ("kalman", "gnss_imu", "joint")


def _at(tr: object, t_ns: np.ndarray) -> np.ndarray:
    t_ref = int(tr.t_ns[0])  # type: ignore[attr-defined]
    q, tt = (t_ns - t_ref) / NS, (tr.t_ns - t_ref) / NS  # type: ignore[attr-defined]
    return np.column_stack([np.interp(q, tt, tr.p[:, k]) for k in range(3)])  # type: ignore[attr-defined]


def main() -> int:
    from kls_fusion.estimation.inertial.standstill import intervals
    from kls_fusion.io.tum import read_tum

    if len(sys.argv) < 3:
        print(__doc__)
        return 2
    data, runs = Path(sys.argv[1]), [Path(a) for a in sys.argv[2:]]
    truth = read_tum(data / "truth" / "trajectory.tum")
    base = read_tum(data / "truth" / "base_trajectory.tum")
    t = np.arange(int(base.t_ns[0]), int(base.t_ns[-1]), NS // 100, dtype=np.int64)
    pb = _at(base, t)
    speed = np.linalg.norm(np.gradient(pb, t / NS, axis=0), axis=1)
    stops = [(a + NS // 2, b - NS // 2) for a, b in intervals(speed < 1e-3, t, 8.0)]  # not the 4 s static start
    t0 = int(truth.t_ns[0])
    print("stops (truth, s):", [(round((a - t0) / NS, 1), round((b - t0) / NS, 1)) for a, b in stops])
    for run in runs:
        from kls_fusion.config import load_config

        on = load_config(run / "config.yaml").standstill.enabled  # the effective config of the run
        cfg = json.loads((run / "report.json").read_text()) if (run / "report.json").exists() else {}
        for step in STEPS:
            path = run / step / "trajectory.tum"
            if not path.exists():
                continue
            est = read_tum(path)
            err = est.p - _at(truth, est.t_ns)
            cells = [f"{run.name:>10} {'on' if on else 'off':>3} {step:>9}",
                     f"RMSE {100 * np.sqrt(np.mean(np.sum(err**2, axis=1))):5.2f} cm",
                     f"about its mean {100 * np.sqrt(np.mean(np.sum((err - err.mean(axis=0))**2, axis=1))):5.2f} cm"]
            for a, b in stops:
                m = (est.t_ns >= a) & (est.t_ns <= b)
                e = err[m]
                span = np.linalg.norm(e.max(axis=0) - e.min(axis=0))
                drift = np.linalg.norm(e[-1] - e[0]) / ((est.t_ns[m][-1] - est.t_ns[m][0]) / NS / 60.0)
                cells.append(f"stop spread {100 * span:5.2f} cm drift {100 * drift:5.2f} cm/min")
            print(" | ".join(cells))
        ev = cfg.get("evaluation") or {}
        if ev:
            print(f"{run.name:>10} cloud: {json.dumps(ev)[:600]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
