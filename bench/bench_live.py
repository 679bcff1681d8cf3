"""Live engine figures on the simulated car run (kls_fusion.sim; ``--platform bike``), printed as a table.

    .venv/bin/python bench/bench_live.py                       # full car run (~7 min), 30 s outage
    .venv/bin/python bench/bench_live.py --duration 120 --outage 60 30
    .venv/bin/python bench/bench_live.py --long-minutes 30     # + memory over a long synthetic replay
    .venv/bin/python bench/bench_live.py --nhc on              # only with vehicle motion constraints

Vehicle motion constraints (``live.nhc_*``): ``--nhc both`` (default) replays twice, without
and with them, and prints the two columns; ``config`` keeps the dataset's config as it is.
The simulator's config.yaml has no ``live`` section, so "on" sets ``live.nhc.enabled`` and
the no-side-slip point ``live.nhc.point_base`` = -``l_ref_axis_base`` of
truth/calibration.yaml (the car's reference point, 0.6 m ahead of and 1.75 m below the
head's axis: what one would measure with a tape), or ``--nhc-point``.

Figures: live position RMSE and heading RMSE against the truth (all poses, and after the
first 30 s of convergence; outage and float-GNSS periods + 2 s excluded, float periods
reported apart), the error at the end of the GNSS
outage and its max during it, replay throughput (x real time, total incl. bag decoding and
engine only), per-IMU-message processing time median/p99, smoother update per GNSS epoch
median/p99 (wall, and CPU time of the engine's thread, which the load of other processes
does not inflate), peak RSS and RSS growth over the replay.  Targets: position <= 5 cm,
heading <= 0.3 deg, outage 30 s <= 50 cm, replay >= 20x, per IMU median <= 0.2 ms /
p99 <= 2 ms, update p99 <= 20 ms.  Note the machine it runs on: the figures scale with
the load of other processes (``os.getloadavg()`` is printed).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NS = 1_000_000_000


class RssSampler:
    """Samples the process RSS (MB) every ``period`` s in a thread."""

    def __init__(self, period: float = 0.5) -> None:
        import psutil

        self.proc = psutil.Process()
        self.samples: list[tuple[float, float]] = []
        self.period = period
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set():
            self.samples.append((time.monotonic() - t0, self.proc.memory_info().rss / 1e6))
            self._stop.wait(self.period)

    def __enter__(self) -> RssSampler:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._t.join()

    def growth(self) -> tuple[float, float]:
        """(peak MB, MB growth from 25 % of the run to its end)."""
        rss = np.array([s[1] for s in self.samples])
        if rss.size < 4:
            return float(rss.max(initial=0.0)), 0.0
        return float(rss.max()), float(rss[-1] - rss[len(rss) // 4])


def simulate_car(out: Path, duration: float | None, outage: tuple[float, float] | None, seed: int,
                 platform: str = "car") -> Path:
    from kls_fusion.sim.dataset import SimSettings, simulate

    settings = SimSettings(platform=platform, duration=duration, seed=seed, points_per_second=1000.0,
                           outages=(outage,) if outage else None, reference_cloud=False, write_scene=False)
    simulate(settings, out)
    return out


class KeyframeTap:
    """Collects the engine's keyframe records while ``replay_bag`` drains them (its report
    has only wall-time statistics; the records also carry the update's thread CPU time)."""

    def __enter__(self) -> list:  # type: ignore[type-arg]
        from kls_fusion.live.engine import LiveEngine

        self.records: list = []  # type: ignore[type-arg]
        self._orig = LiveEngine.drain_keyframe_log
        records, orig = self.records, self._orig

        def drain(engine: LiveEngine) -> list:  # type: ignore[type-arg]
            out = orig(engine)
            records.extend(out)
            return out

        LiveEngine.drain_keyframe_log = drain  # type: ignore[method-assign]
        return self.records

    def __exit__(self, *exc: object) -> None:
        from kls_fusion.live.engine import LiveEngine

        LiveEngine.drain_keyframe_log = self._orig  # type: ignore[method-assign]


def nhc_point_from_truth(data: Path) -> list[float] | None:
    """-l_ref_axis_base of the simulation's truth/calibration.yaml (base axes), if present."""
    import yaml

    path = data / "truth" / "calibration.yaml"
    if not path.exists():
        return None
    ref = (yaml.safe_load(path.read_text()).get("extrinsics") or {}).get("l_ref_axis_base")
    return None if ref is None else [-float(x) for x in ref]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=None, help="seconds of the car run (default: full run)")
    ap.add_argument("--outage", type=float, nargs=2, default=[200.0, 30.0], metavar=("START", "LENGTH"))
    ap.add_argument("--no-outage", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--platform", choices=("car", "bike"), default="car", help="simulated platform (default car)")
    ap.add_argument("--dataset", help="use this simulated dataset folder instead of simulating")
    ap.add_argument("--keep", help="keep the dataset and replay outputs here")
    ap.add_argument("--long-minutes", type=float, default=0.0, help="also replay a long synthetic run (memory)")
    ap.add_argument("--nhc", choices=("both", "on", "off", "config"), default="both",
                    help="vehicle motion constraints: replay without and with (default), only on/off, or as configured")
    ap.add_argument("--nhc-point", type=float, nargs=3, metavar=("X", "Y", "Z"),
                    help="live.nhc.point_base (m, base_link axes; default: from the truth calibration)")
    ap.add_argument("--nhc-sigma", type=float, nargs=2, metavar=("LAT", "VERT"),
                    help="live.nhc.sigma_lateral_mps / sigma_vertical_mps (default: the config's)")
    args = ap.parse_args()

    from kls_fusion.config import load_config, replace

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_live_"))
    work.mkdir(parents=True, exist_ok=True)
    outage = None if args.no_outage else (float(args.outage[0]), float(args.outage[1]))
    if args.dataset:
        data = Path(args.dataset)
    else:
        data = work / args.platform
        if not (data / "bag").exists():
            t0 = time.perf_counter()
            simulate_car(data, args.duration, outage, args.seed, args.platform)
            print(f"simulated {data} in {time.perf_counter() - t0:.0f} s")
    cfg = load_config(data / "config.yaml")
    variants = {"both": ["off", "on"], "on": ["on"], "off": ["off"], "config": ["config"]}[args.nhc]
    point = args.nhc_point if args.nhc_point is not None else nhc_point_from_truth(data)
    columns = []
    for name in variants:
        c = cfg
        if name != "config":
            live: dict[str, object] = {"nhc.enabled": name == "on"}
            if name == "on" and point is not None:
                live["nhc.point_base"] = [float(x) for x in point]
            if args.nhc_sigma is not None:
                live["nhc.sigma_lateral_mps"], live["nhc.sigma_vertical_mps"] = map(float, args.nhc_sigma)
            c = replace(cfg, live=live)
        label = {"on": "NHC on", "off": "NHC off"}.get(name, "as configured")
        if c.live.nhc.enabled:
            label += f" (point {c.live.nhc.point_base}, sigma {c.live.nhc.sigma_lateral_mps:g}/" \
                     f"{c.live.nhc.sigma_vertical_mps:g} m/s)"
        columns.append((label, evaluate(data, c, work / f"replay_{name}")))
    print(f"\nlive engine on {data} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    for i, (label, _) in enumerate(columns):
        print(f"  [{i + 1}] {label}")
    names = [r[0] for r in columns[0][1]]
    w = max(len(n) for n in names)
    vw = max(22, *(len(r[1]) for _, rows in columns for r in rows))
    head = "".join(f"{f'[{i + 1}]':<{vw + 1}}" for i in range(len(columns)))
    print(f"  {'':<{w}}  {head}target")
    for j, name in enumerate(names):
        vals = "".join(f"{rows[j][1]:<{vw + 1}}" for _, rows in columns)
        print(f"  {name:<{w}}  {vals}{columns[0][1][j][2]}")

    if args.long_minutes > 0:
        long_replay(work, args.long_minutes)
    return 0


def evaluate(data: Path, cfg: object, out: Path) -> list[tuple[str, str, str]]:
    """Replay the dataset's bag with ``cfg`` into ``out``; the table rows (name, value, target)."""
    from kls_fusion.commands.replay import replay_bag
    from kls_fusion.io.tum import read_tum
    from kls_fusion.live.feed import pose_errors

    with RssSampler() as rss, KeyframeTap() as records:
        rep = replay_bag(data / "bag", cfg, out, overwrite=True)  # type: ignore[arg-type]
    peak, growth = rss.growth()
    cpu_gnss = np.array([r.cpu_s for r in records if r.gnss]) * 1e3
    est = read_tum(out / "trajectory.tum")
    truth = read_tum(data / "truth" / "trajectory.tum")
    inside = (est.t_ns >= truth.t_ns[0]) & (est.t_ns <= truth.t_ns[-1])
    est = est.select(inside)
    err, heading = pose_errors(est, truth)
    heading = np.degrees(heading)
    rel = (est.t_ns - truth.t_ns[0]) / NS
    # outages and float-GNSS periods from the simulation's truth (truth/gnss.npz)
    in_outage = np.zeros(rel.shape, dtype=bool)
    in_float = np.zeros(rel.shape, dtype=bool)
    end_err = max_err = end_heading = float("nan")
    outage_len = 0.0
    g = np.load(data / "truth" / "gnss.npz")
    tg = (g["t_ns"] - truth.t_ns[0]) / NS
    missing = ~g["published"].astype(bool)
    if missing.any():  # the longest run of unpublished epochs is the outage
        idx = np.flatnonzero(missing)
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
        longest = max(runs, key=len)
        o0, o1 = tg[longest[0]], tg[min(longest[-1] + 1, tg.size - 1)]
        outage_len = o1 - o0
        in_outage = (rel >= o0) & (rel < o1 + 2.0)  # + 2 s of recovery
        during = (rel >= o0) & (rel < o1)
        if during.any():
            end_err, max_err = float(err[during][-1]), float(err[during].max())
            end_heading = float(heading[during][-1])
    tf = tg[g["floating"].astype(bool)]
    if tf.size:
        j = np.clip(np.searchsorted(tf, rel), 1, tf.size - 1)
        in_float = np.minimum(np.abs(rel - tf[j - 1]), np.abs(tf[j] - rel)) < 2.0
    ok = ~in_outage & ~in_float
    conv = ok & (rel > 30.0)

    def rmse(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q)) if x.size else float("nan")

    im, up = rep["imu_message"], rep["smoother_update_gnss_epoch"]
    h = rep["health"]
    return [
        ("position RMSE fixed GNSS (all / after 30 s)", f"{rmse(err[ok]) * 100:.1f} / {rmse(err[conv]) * 100:.1f} cm",
         "<= 5 cm"),
        ("position RMSE in float-GNSS periods", f"{rmse(err[in_float]) * 100:.1f} cm" if in_float.any() else "-", ""),
        ("heading RMSE fixed GNSS (all / after 30 s)", f"{rmse(heading[ok]):.3f} / {rmse(heading[conv]):.3f} deg",
         "<= 0.3 deg"),
        (f"GNSS outage {outage_len:.0f} s: error at end / max", f"{end_err * 100:.0f} / {max_err * 100:.0f} cm",
         "<= 50 cm (30 s)"),
        ("heading error at the end of the outage", f"{end_heading:+.3f} deg", ""),
        ("replay throughput wall (total / engine only)",
         f"{rep['throughput_x_realtime']:.1f}x / {rep['engine_throughput_x_realtime']:.1f}x", ">= 20x"),
        ("replay throughput per CPU second (total)", f"{rep['cpu_throughput_x_realtime']:.1f}x", "(load-free)"),
        ("per IMU message median / p99", f"{im['median_ms']:.3f} / {im['p99_ms']:.3f} ms", "<= 0.2 / 2 ms"),
        ("smoother update per GNSS epoch median / p99", f"{up['median_ms']:.2f} / {up['p99_ms']:.2f} ms", "p99 <= 20 ms"),
        ("  the same in thread CPU time", f"{pct(cpu_gnss, 50):.2f} / {pct(cpu_gnss, 99):.2f} ms", "(load-free)"),
        ("RSS peak / growth over the last 3/4", f"{peak:.0f} / {growth:+.1f} MB", "bounded"),
        ("run length / first pose after", f"{rep['duration_s']:.0f} s / {rel[0]:.1f} s", ""),
        ("IMU delay / gyro-z scale estimated",
         f"{h['imu_delay_s'] * 1e3:.2f} ms / {(h['gyro_z_scale'] - 1) * 1e6:.0f} ppm", ""),
        ("smoother factor slots / values at the end", f"{h['factor_slots']} / {h['values']}", "bounded"),
        ("keyframes / with an NHC factor / update failures",
         f"{h['keyframes']} / {h.get('nhc_factors', 0)} / {h['update_failures']}", ""),
    ]


def long_replay(work: Path, minutes: float) -> None:
    """Memory over a long replay: a synthetic run of ``minutes`` through the engine."""
    from kls_fusion.live.engine import LiveEngine
    from kls_fusion.live.feed import run_engine
    from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize

    run = synthesize(SyntheticSettings(duration_s=minutes * 60.0, seed=3))
    eng = LiveEngine(run.config, auto_update=False)
    with RssSampler(1.0) as rss:
        res = run_engine(eng, run.imu, run.gnss, run.frame_angles, collect=False)
    peak, growth = rss.growth()
    h = res.health
    print(f"\nlong synthetic replay: {minutes:.0f} min in {res.wall_s:.0f} s ({minutes * 60 / res.wall_s:.1f}x), "
          f"{h['keyframes']} keyframes, {h['restarts']} restarts; RSS peak {peak:.0f} MB, growth over the last "
          f"3/4 {growth:+.1f} MB; smoother {h['factor_slots']} factor slots / {h['values']} values at the end")


if __name__ == "__main__":
    sys.exit(main())
