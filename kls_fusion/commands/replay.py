"""``kls-fusion replay BAG --config FILE --out DIR``: the live engine fed from a bag, no ROS.

Reads the IMU, GNSS and encoder topics in log-time order (streaming, decoded in chunks
with the msg_adapters fast paths), feeds :class:`~kls_fusion.live.engine.LiveEngine` as
fast as it can (the arrival order is the bag's log time, so a recording's real latencies
and reordering are replayed), and writes

* ``DIR/trajectory.tum``: the live pose of imu in map at every IMU sample (physical time);
* ``DIR/replay.json``: per-IMU-message processing time (``add_imu``: propagation and
  output) median/p99, smoother update per keyframe / per GNSS epoch median/p99/max,
  throughput (bag time / wall time, total and engine-only; bag time / CPU time, which
  does not depend on what else runs on the machine), the engine's final health, the map
  origin;
* ``DIR/config.yaml``: the effective configuration.

The folder is locked while the replay runs; one holding an earlier replay's outputs is refused
unless ``--overwrite``.  trajectory.tum is written as ``trajectory.tum.partial`` and renamed at
the end, replay.json last.
"""
from __future__ import annotations

import argparse
import json
import time
from array import array
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from kls_fusion.config import Config

NS = 1_000_000_000


def _stats(seconds: np.ndarray) -> dict[str, float]:
    if seconds.size == 0:
        return {"count": 0}
    ms = seconds * 1e3
    return {"count": int(ms.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}


class _TumWriter:
    """Streams poses as TUM lines (t with ns resolution, same format as kls_fusion.io.tum)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fh = open(path, "w")
        self.fh.write("# timestamp tx ty tz qx qy qz qw\n")
        self.n = 0

    def write(self, t_ns: int, p: np.ndarray, q: np.ndarray) -> None:
        s, ns = divmod(int(t_ns), NS)
        self.fh.write(f"{s}.{ns:09d} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")
        self.n += 1

    def close(self) -> None:
        self.fh.close()


REPLAY_OUTPUTS = ("trajectory.tum", "replay.json", "config.yaml")


def replay_bag(bag: str | Path, cfg: Config, out_dir: str | Path, *, chunk: int = 5000,
               overwrite: bool = False) -> dict[str, Any]:
    """Run the engine over ``bag``; write the outputs into ``out_dir``; return the report."""
    from kls_fusion.config import dump_config
    from kls_fusion.io.bags import BagReader
    from kls_fusion.io.output_folder import (
        atomic_output,
        claim_folder,
        commit,
        partial_path,
        remove_path_quietly,
        write_text_atomic,
    )
    from kls_fusion.live.engine import LiveEngine
    from msg_adapters.joint_state import frame_angles_from_msgs
    from msg_adapters.navsatfix import gnss_from_msgs
    from msg_adapters.raw import frame_angles_from_raw, imu_from_raw

    out = Path(out_dir)
    tp = cfg.topics
    per_imu = array("d")
    keyframes: list[Any] = []
    last_t = [-(2**62)]
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    engine_s = [0.0]
    first_log: list[int] = []
    last_log = [0]

    with ExitStack() as stack, BagReader(bag) as reader:
        reader.require(tp.imu, "sensor_msgs/msg/Imu")
        reader.require(tp.gnss, "sensor_msgs/msg/NavSatFix")
        names = [tp.imu, tp.gnss] + ([tp.frame_angle] if tp.frame_angle in reader.topics else [])
        # the bag opened and holds the topics: only now is anything written
        lock = claim_folder(out, REPLAY_OUTPUTS, overwrite=overwrite)
        stack.callback(lock.release)
        with atomic_output(out / "config.yaml") as tmp:
            dump_config(cfg, tmp)
        engine = LiveEngine(cfg, auto_update=False)
        tum = _TumWriter(partial_path(out / "trajectory.tum"))

        def discard() -> None:  # left by an error or an interrupt: no trajectory.tum, no partial file
            if not tum.fh.closed:
                tum.close()
                remove_path_quietly(tum.path)

        stack.callback(discard)

        def feed(buf: list[tuple[str, int, Any]]) -> None:
            if not buf:
                return
            imu_raw = [b[2] for b in buf if b[0] == tp.imu]
            enc_raw = [b[2] for b in buf if b[0] == tp.frame_angle]
            imu = imu_from_raw(imu_raw, topic=tp.imu) if imu_raw else None
            enc = None
            if enc_raw:
                enc = frame_angles_from_raw(enc_raw, tp.frame_joint_name, topic=tp.frame_angle, allow_missing=True)
                if len(enc) != len(enc_raw):  # some messages without the joint: map one by one
                    enc = None
            i_imu = i_enc = 0
            a0 = time.perf_counter()
            for topic, t_log, raw in buf:
                if topic == tp.imu:
                    assert imu is not None
                    a = time.perf_counter()
                    pose = engine.add_imu(int(imu.t_ns[i_imu]), imu.gyro[i_imu], imu.accel[i_imu])
                    per_imu.append(time.perf_counter() - a)
                    engine.update()
                    i_imu += 1
                    if pose is not None and pose.t_ns > last_t[0]:
                        last_t[0] = pose.t_ns
                        tum.write(pose.t_ns, pose.p, pose.q)
                elif topic == tp.gnss:
                    msg = reader.deserialize(raw, "sensor_msgs/msg/NavSatFix", topic=topic, t_ns=t_log)
                    engine.add_gnss(gnss_from_msgs([msg], topic=topic))
                else:
                    if enc is not None:
                        engine.add_frame_angles(enc.select(slice(i_enc, i_enc + 1)))
                        i_enc += 1
                    else:
                        msg = reader.deserialize(raw, "sensor_msgs/msg/JointState", topic=topic, t_ns=t_log)
                        fa = frame_angles_from_msgs([msg], tp.frame_joint_name, topic=topic, allow_missing=True)
                        if len(fa):
                            engine.add_frame_angles(fa)
            engine_s[0] += time.perf_counter() - a0
            keyframes.extend(engine.drain_keyframe_log())

        buf: list[tuple[str, int, Any]] = []
        for topic, t_log, raw, _ in reader.raw_messages(names):
            if not first_log:
                first_log.append(t_log)
            last_log[0] = t_log
            buf.append((topic, t_log, raw))
            if len(buf) >= chunk:
                feed(buf)
                buf = []
        feed(buf)
        tum.close()
        commit(tum.path, out / "trajectory.tum")
        report = _report(bag, engine, tum.n, per_imu, keyframes, engine_s[0], wall0, cpu0, first_log, last_log[0])
        write_text_atomic(out / "replay.json", json.dumps(report, indent=2, default=str))
    return report


def _report(bag: str | Path, engine: Any, poses: int, per_imu: array, keyframes: list[Any], engine_s: float,
            wall0: float, cpu0: float, first_log: list[int], last_log: int) -> dict[str, Any]:
    """replay.json's content (see the module doc)."""
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    duration = (last_log - first_log[0]) / NS if first_log else 0.0
    upd = np.array([k.duration_s for k in keyframes])
    upd_gnss = np.array([k.duration_s for k in keyframes if k.gnss])
    report = {
        "bag": str(bag),
        "duration_s": duration,
        "wall_s": wall,
        "engine_wall_s": engine_s,
        "throughput_x_realtime": duration / wall if wall > 0 else float("inf"),
        "cpu_s": cpu,
        "cpu_throughput_x_realtime": duration / cpu if cpu > 0 else float("inf"),
        "engine_throughput_x_realtime": duration / engine_s if engine_s > 0 else float("inf"),
        "poses": poses,
        "imu_message": _stats(np.frombuffer(per_imu, dtype=float)),
        "smoother_update": _stats(upd),
        "smoother_update_gnss_epoch": _stats(upd_gnss),
        "origin_lla": None if engine.origin_lla is None else [float(x) for x in engine.origin_lla],
        "health": {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in engine.health().items()},
    }
    return report


def run(args: argparse.Namespace) -> int:
    from kls_fusion.config import load_config

    cfg = load_config(args.config)
    rep = replay_bag(args.bag, cfg, args.out, overwrite=getattr(args, "overwrite", False))
    im, up = rep["imu_message"], rep["smoother_update_gnss_epoch"]
    print(f"replayed {rep['duration_s']:.1f} s in {rep['wall_s']:.1f} s ({rep['throughput_x_realtime']:.1f}x real time), "
          f"{rep['poses']} poses -> {Path(args.out) / 'trajectory.tum'}")
    if im.get("count"):
        print(f"per IMU message: median {im['median_ms']:.3f} ms, p99 {im['p99_ms']:.3f} ms")
    if up.get("count"):
        print(f"smoother update per GNSS epoch: median {up['median_ms']:.2f} ms, p99 {up['p99_ms']:.2f} ms")
    print(f"final state: {rep['health']['state']}")
    return 0
