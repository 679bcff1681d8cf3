"""Soak benchmark: the live fusion node and the recorder over DDS on loopback, fed by ``kls-fusion play``.

    .venv/bin/python bench/bench_soak.py                          # 1 min of data at rate 1 and as fast as possible
    .venv/bin/python bench/bench_soak.py --minutes 5 --rates 1,2,4,0
    .venv/bin/python bench/bench_soak.py --minutes 60 --rates 1   # an hour (needs ~2 x 26 GB of disk)

A simulated bag (``kls_fusion.sim.analytic_run``: 400 Hz IMU, 7 Hz GNSS, 100 Hz encoder, and
PointCloud2 messages of random points at ``--points-hz`` carrying ``--points-per-second``
points) is written once; then, per rate of ``--rates`` (0 = as fast as the machine allows),
three processes run as in ``test/nodes/test_nodes_dds.py``: ``kls-fusion node fusion``,
``kls-fusion node recorder`` (reliable subscriptions) and ``kls-fusion play BAG --rate R``,
in a fresh DDS domain restricted to 127.0.0.1 (CycloneDDS, no multicast).

Figures per rate: the rate achieved (bag seconds / playback seconds); messages lost per topic
by the recorder (published by the player minus found in the recorder's splits); the inputs
received by the fusion node (from the rates of its /diagnostics, integrated over time), the
/kls/odometry poses it published, its processing time per IMU message (median / p99 of its
last diagnostics) and the smoother state at the end; RSS of each node sampled every ``--sample-s`` (start
of playback, maximum, end, and the linear trend in MB/min over the second half of the
playback: flat means no leak); CPU seconds per wall-clock second of playback of each node
(1.0 = one core).  The playback window is the span of the recorder's receive times.
The highest rate at which the recorder lost nothing is printed at the end.  Every run is
bounded: a node that has not finished within (bag duration / rate) + ``--slack-s`` is killed
and the run reported as incomplete.  The machine's load (``os.getloadavg()``) is printed:
on a shared machine the figures, the rate achieved at 0 and the losses at high rates depend on it.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from kls_fusion.transport.processes import loopback_env, spawn_cli, stop  # noqa: E402

NS = 1_000_000_000
def make_bag(path: Path, minutes: float, points_per_second: float, points_hz: float, seed: int) -> tuple[Any, dict]:
    """Simulate and write the bag; returns (config, messages per topic)."""
    from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize, write_bag

    run = synthesize(SyntheticSettings(duration_s=minutes * 60.0, seed=seed))
    counts = write_bag(run, str(path), points_hz=points_hz, points_per_message=int(points_per_second / points_hz))
    return run.config, counts


class Sampler:
    """RSS (MB) and CPU seconds (user + system) of processes, sampled on demand."""

    def __init__(self, procs: dict[str, subprocess.Popen[bytes]]) -> None:
        import psutil

        self.ps = {k: psutil.Process(p.pid) for k, p in procs.items()}
        self.rss: dict[str, list[tuple[float, float]]] = {k: [] for k in procs}
        self.cpu: dict[str, list[tuple[float, float]]] = {k: [] for k in procs}

    def sample(self) -> None:
        now = time.time()  # the recorder stamps messages with the wall clock too
        for k, p in self.ps.items():
            try:
                with p.oneshot():
                    if p.status() == "zombie":  # ended, not reaped yet: no figures
                        continue
                    rss = p.memory_info().rss / 1e6
                    c = p.cpu_times()
            except Exception:  # noqa: S112 - the process ended
                continue
            self.rss[k].append((now, rss))
            self.cpu[k].append((now, c.user + c.system))


def _diag_values(arr: Any) -> list[tuple[str, dict[str, str]]]:
    return [(s.name, {kv.key: kv.value for kv in s.values}) for s in arr.status]


class DiagMonitor:
    """/diagnostics of the nodes: which are up; the fusion node's received inputs and odometry."""

    def __init__(self) -> None:
        from kls_fusion.transport.base import QosProfile
        from kls_fusion.transport.dds_transport import DdsTransport

        self.tr = DdsTransport()
        self.names: set[str] = set()
        self.inputs: dict[str, float] = {}
        self._last_inputs_ns: int | None = None
        self.odometry = 0
        self.smoother: dict[str, str] = {}  # the last values of the fusion node's smoother status
        self.tr.create_subscription("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", self._on,
                                    QosProfile("reliable", 100))

    def _on(self, arr: Any) -> None:
        stamp = arr.header.stamp.sec * NS + arr.header.stamp.nanosec
        for name, values in _diag_values(arr):
            self.names.add(name)
            if name == "kls_fusion: inputs":
                if self._last_inputs_ns is not None:
                    dt = (stamp - self._last_inputs_ns) / NS
                    for k, v in values.items():
                        m = re.fullmatch(r"rate (.+) Hz", k)
                        if m:
                            self.inputs[m.group(1)] = self.inputs.get(m.group(1), 0.0) + float(v) * dt
                self._last_inputs_ns = stamp
            elif name == "kls_fusion: smoother" and "odometry_published" in values:
                self.odometry = max(self.odometry, int(float(values["odometry_published"])))
                self.smoother = values

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.tr.spin_once(min(0.1, max(end - time.monotonic(), 0.0)))

    def close(self) -> None:
        self.tr.shutdown()


def _recorded(folder: Path) -> tuple[dict[str, int], float, float]:
    """Messages per topic in the recorder's splits, and the first / last receive time (s since the epoch)."""
    from kls_fusion.io.bags import BagReader

    out: dict[str, int] = {}
    t0, t1 = float("inf"), float("-inf")
    for split in sorted(folder.glob("kls_*/split_*")):
        with BagReader(split) as r:
            for topic, info in r.topics.items():
                out[topic] = out.get(topic, 0) + info.count
            if r.message_count:
                t0, t1 = min(t0, r.start_ns / NS), max(t1, r.end_ns / NS)
    return out, t0, t1


def _published(log: Path) -> dict[str, int]:
    text = log.read_text(errors="replace")
    m = re.search(r"published \d+ messages: (.*)", text)
    if not m:
        return {}
    return {t: int(n) for t, n in (item.rsplit(" ", 1) for item in m.group(1).split(", "))}


def _trend(samples: list[tuple[float, float]]) -> float:
    """MB per minute of a least-squares line through (t, rss) of the second half of the samples."""
    samples = samples[len(samples) // 2:]
    if len(samples) < 3:
        return float("nan")
    t = np.array([s[0] for s in samples])
    r = np.array([s[1] for s in samples])
    return float(np.polyfit(t - t[0], r, 1)[0] * 60.0)


def soak(bag: Path, cfg_path: Path, duration_s: float, rate: float, work: Path, sample_s: float,
         slack_s: float) -> dict[str, Any]:
    """One run at ``rate``; returns its figures."""
    env = loopback_env(pythonpath=ROOT)
    os.environ.update({k: env[k] for k in ("CYCLONEDDS_URI", "ROS_DOMAIN_ID")})
    work.mkdir(parents=True, exist_ok=True)
    rec_dir = work / "rec"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    res: dict[str, Any] = {"rate": rate, "complete": False}
    monitor = DiagMonitor()
    try:
        procs["fusion"] = spawn_cli(["node", "fusion", "--transport", "dds", "--config", str(cfg_path)], env,
                                    work / "fusion.log", cwd=ROOT)
        procs["recorder"] = spawn_cli(["node", "recorder", "--transport", "dds", "--config", str(cfg_path), "--out",
                                       str(rec_dir)], env, work / "recorder.log", cwd=ROOT)
        end = time.monotonic() + 90.0
        while time.monotonic() < end and not {"kls_fusion: smoother", "kls_fusion: recorder"} <= monitor.names:
            monitor.spin(0.2)
        if not {"kls_fusion: smoother", "kls_fusion: recorder"} <= monitor.names:
            res["error"] = "the nodes did not come up within 90 s"
            return res
        procs["player"] = spawn_cli(["play", str(bag), "--transport", "dds", "--rate", str(rate), "--start-delay",
                                     "2.0"], env, work / "play.log", cwd=ROOT)
        sampler = Sampler(procs)
        monitor.spin(2.0)  # the player's discovery delay
        t_start = time.time()
        sampler.sample()
        limit = t_start + (duration_s / rate if rate > 0 else duration_s * 2.0) + slack_s
        next_sample = t_start + sample_s
        while procs["player"].poll() is None and time.time() < limit:
            monitor.spin(min(0.2, sample_s))
            if time.time() >= next_sample:
                sampler.sample()
                next_sample += sample_s
        sampler.sample()
        if procs["player"].poll() is None:
            res["error"] = f"playback did not finish within {limit - t_start:.0f} s"
            stop(procs["player"], timeout=5.0)
        monitor.spin(3.0)  # let the last messages and diagnostics arrive
        res["rc_fusion"] = stop(procs["fusion"], timeout=30.0)
        res["rc_recorder"] = stop(procs["recorder"], timeout=120.0)
        res["published"] = _published(work / "play.log")
        res["recorded"], t_start, t_end = _recorded(rec_dir)  # playback = the span of the receive times
        if not t_end > t_start:
            res["error"] = "the recorder recorded nothing"
            return res
        res["wall_s"] = t_end - t_start
        res["achieved_rate"] = duration_s / max(t_end - t_start, 1e-9)
        res["fusion_inputs"] = {k: int(round(v)) for k, v in monitor.inputs.items()}
        res["odometry"] = monitor.odometry
        res["smoother"] = dict(monitor.smoother)
        for k in ("fusion", "recorder", "player"):
            rss = [s for s in sampler.rss[k] if t_start - sample_s <= s[0] <= t_end + sample_s]
            cpu = [s for s in sampler.cpu[k] if t_start - sample_s <= s[0] <= t_end + sample_s]
            if rss:
                res[f"rss_{k}"] = (rss[0][1], max(r for _, r in rss), rss[-1][1], _trend(rss))
            if len(cpu) >= 2:
                res[f"cpu_{k}"] = (cpu[-1][1] - cpu[0][1]) / max(cpu[-1][0] - cpu[0][0], 1e-9)
        res["complete"] = "error" not in res and bool(res["published"])
        return res
    finally:
        monitor.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


def _fmt_rate(rate: float) -> str:
    return "max" if rate <= 0 else f"{rate:g}"


def print_table(results: list[dict[str, Any]], topics: list[str]) -> None:
    print()
    head = f"{'rate':>5} {'achieved':>9} {'wall s':>7}  " + "  ".join(f"{'lost ' + t:>26}" for t in topics)
    print("recorder: messages lost per topic (published by the player - found in the splits)")
    print(head)
    for r in results:
        if not r.get("published"):
            print(f"{_fmt_rate(r['rate']):>5}  incomplete: {r.get('error', '?')}")
            continue
        lost = "  ".join(f"{r['published'].get(t, 0) - r['recorded'].get(t, 0):>26d}" for t in topics)
        print(f"{_fmt_rate(r['rate']):>5} {r['achieved_rate']:>8.2f}x {r['wall_s']:>7.1f}  {lost}")
    print()
    print("fusion node: inputs received (from its /diagnostics rates) / published, odometry poses published")
    print(f"{'rate':>5}  " + "  ".join(f"{t:>24}" for t in topics) + f"  {'odometry':>9}  {'IMU ms p50/p99':>14}"
          "  state")
    for r in results:
        if not r.get("published"):
            continue
        cells = "  ".join(f"{r['fusion_inputs'].get(t, 0):>11d} / {r['published'].get(t, 0):<10d}" for t in topics)
        sm = r.get("smoother", {})
        ms = f"{sm.get('imu_ms_median', '-')}/{sm.get('imu_ms_p99', '-')}"
        print(f"{_fmt_rate(r['rate']):>5}  {cells}  {r['odometry']:>9d}  {ms:>14}  {sm.get('state', '-')}")
    print()
    print("resources over the playback: RSS MB (start / max / end, trend MB/min over the second half), "
          "CPU s per wall-clock s")
    print(f"{'rate':>5}  {'node':<9} {'RSS start':>9} {'max':>8} {'end':>8} {'MB/min':>8} {'CPU s/s':>8}")
    for r in results:
        for k in ("fusion", "recorder", "player"):
            if f"rss_{k}" in r:
                a, m, e, tr = r[f"rss_{k}"]
                print(f"{_fmt_rate(r['rate']):>5}  {k:<9} {a:>9.1f} {m:>8.1f} {e:>8.1f} {tr:>+8.2f} "
                      f"{r.get(f'cpu_{k}', float('nan')):>8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=1.0, help="length of the simulated bag")
    ap.add_argument("--rates", default="1,0", help="comma-separated playback rates; 0 = as fast as possible")
    ap.add_argument("--points-per-second", type=float, default=300_000.0)
    ap.add_argument("--points-hz", type=float, default=10.0, help="PointCloud2 messages per second")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sample-s", type=float, default=1.0, help="RSS / CPU sampling period")
    ap.add_argument("--slack-s", type=float, default=120.0, help="time allowed beyond the expected playback time")
    ap.add_argument("--work", default="", help="folder for the bag and the recordings (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the bag and the recordings")
    args = ap.parse_args()
    import tempfile

    from kls_fusion.config import dump_config, replace

    rates = [float(x) for x in args.rates.split(",") if x.strip()]
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="kls_soak_"))
    work.mkdir(parents=True, exist_ok=True)
    # ~20 B per point (x, y, z, intensity, t) + small messages; the bag and one recording at a time
    need_mb = args.minutes * 60.0 * (args.points_per_second * 20 + 60_000) / 1e6 * 2.2
    free_mb = shutil.disk_usage(work).free / 1e6
    if free_mb < need_mb:
        sys.exit(f"bench_soak: {work} has {free_mb:.0f} MB free, the run needs about {need_mb:.0f} MB")
    print(f"load average before: {os.getloadavg()}  ({os.cpu_count()} cores)", flush=True)
    t0 = time.monotonic()
    bag = work / "bag"
    cfg, counts = make_bag(bag, args.minutes, args.points_per_second, args.points_hz, args.seed)
    from kls_fusion.io.bags import BagReader

    with BagReader(bag) as reader:
        duration_s = (reader.end_ns - reader.start_ns) / NS
    print(f"bag: {duration_s:.0f} s, {sum(counts.values())} messages "
          f"({', '.join(f'{t} {n}' for t, n in counts.items())}), "
          f"{sum(f.stat().st_size for f in bag.glob('*')) / 1e6:.0f} MB, written in {time.monotonic() - t0:.0f} s",
          flush=True)
    cfg = replace(cfg, recorder={"reliable": True, "flush_interval_s": 1.0, "min_free_space_mb": 100.0})
    cfg_path = work / "config.yaml"
    dump_config(cfg, cfg_path)
    results = []
    for rate in rates:
        t1 = time.monotonic()
        r = soak(bag, cfg_path, duration_s, rate, work / f"rate_{_fmt_rate(rate)}", args.sample_s, args.slack_s)
        print(f"rate {_fmt_rate(rate)}: {'done' if r['complete'] else 'INCOMPLETE: ' + r.get('error', '?')} in "
              f"{time.monotonic() - t1:.0f} s; load average {os.getloadavg()}", flush=True)
        results.append(r)
        if not args.keep:
            shutil.rmtree(work / f"rate_{_fmt_rate(rate)}" / "rec", ignore_errors=True)
    topics = sorted(counts)
    print_table(results, topics)
    lossless = [r for r in results if r["complete"]
                and all(r["published"].get(t, 0) == r["recorded"].get(t, 0) for t in topics)]
    if lossless:
        best = max(lossless, key=lambda r: r["achieved_rate"])
        print(f"\nhighest rate without loss at the recorder: {best['achieved_rate']:.2f}x real time "
              f"(--rate {_fmt_rate(best['rate'])})")
    else:
        print("\nthe recorder lost messages at every rate run")
    print(f"load average after: {os.getloadavg()}")
    if not args.keep and not args.work:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
