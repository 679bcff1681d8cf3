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

The run ends with its quality checks (``replay.json["quality"]``, ``["checks"]``): whether
the engine aligned and published poses, its state at the end of the bag, time jumps that
reset it, GNSS fixes dropped for clock disagreement or rejected by the innovation gate.  A
failed check raises :class:`~kls_fusion.errors.QualityError` (exit 3) after everything is
written; a bag without GNSS or IMU messages is a :class:`~kls_fusion.errors.DataError`
(exit 1) before anything is written.  The engine's warnings (time jumps, clock
disagreement) go to stderr as they happen.

The folder is locked while the replay runs; one holding an earlier replay's outputs is refused
unless ``--overwrite``.  trajectory.tum is written as ``trajectory.tum.partial`` and renamed at
the end, replay.json last.
"""
from __future__ import annotations

import argparse
import sys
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


def replay_checks(engine: Any, n_poses: int) -> list[Any]:
    """The replay's quality findings (:class:`kls_fusion.types.Check`)."""
    from kls_fusion.evaluation.quality import graded
    from kls_fusion.live.engine import DEAD_RECKONING, TRACKING
    from kls_fusion.types import FAIL, PASS, WARN, Check

    c = engine.counters
    checks = []
    reason = engine.not_aligned_reason()
    if c.alignments == 0 or n_poses == 0:
        checks.append(Check("replay.aligned", FAIL, f"{n_poses} poses published; {reason or engine.align_status}",
                            float(n_poses), 1.0))
    else:
        checks.append(Check("replay.aligned", PASS, f"{n_poses} poses published; {engine.align_status}",
                            float(n_poses), 1.0))
    state = engine.state
    if state == TRACKING:
        checks.append(Check("replay.final_state", PASS, "tracking at the end of the bag"))
    elif state == DEAD_RECKONING:
        age = engine.health().get("gnss_age_s", float("nan"))
        checks.append(Check("replay.final_state", WARN,
                            f"dead reckoning at the end of the bag, {age:.1f} s after the last accepted GNSS fix",
                            float(age), engine.outage_ns() / NS))
    elif c.alignments > 0:
        checks.append(Check("replay.final_state", FAIL, f"{state} at the end of the bag after tracking: {reason}"))
    jumps = engine.time_jumps
    if jumps:
        listed = "; ".join(f"{j['topic']} {j['jump_s']:+.3f} s at stamp {j['from_s']:.3f} s" for j in jumps[:5])
        checks.append(Check("replay.time_jumps", WARN, f"{len(jumps)} time jumps reset the engine: {listed}",
                            float(len(jumps)), 0.0))
    else:
        checks.append(Check("replay.time_jumps", PASS, "no time jump", 0.0, 0.0))
    if c.gnss_clock_mismatch:
        checks.append(Check("replay.gnss_clock", WARN,
                            f"{c.gnss_clock_mismatch} of {c.gnss} GNSS fixes dropped: stamps more than "
                            f"live.max_time_jump_s off the IMU's", float(c.gnss_clock_mismatch), 0.0))
    offered = c.gnss_used + c.gnss_rejected
    if offered:
        checks.append(graded("replay.gnss_rejected", c.gnss_rejected / offered, 0.1, 0.5,
                             "fraction of GNSS epochs rejected by the innovation gate"))
    return checks


REPLAY_OUTPUTS = ("trajectory.tum", "replay.json", "config.yaml")


def replay_bag(bag: str | Path, cfg: Config, out_dir: str | Path, *, chunk: int = 5000,
               check: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Run the engine over ``bag``; write the outputs into ``out_dir``; return the report.

    ``check``: raise :class:`~kls_fusion.errors.QualityError` (after writing) when a quality
    check fails; ``overwrite``: replace an earlier replay's outputs in ``out_dir``."""
    from kls_fusion.config import dump_config
    from kls_fusion.errors import DataError, MessageError, QualityError
    from kls_fusion.evaluation.quality import verdict
    from kls_fusion.io import json_safe
    from kls_fusion.io.bags import BagReader
    from kls_fusion.io.input_checks import check_bad_fraction, describe_dropped, describe_skipped, usable_imu
    from kls_fusion.io.output_folder import (
        atomic_output,
        claim_folder,
        commit,
        partial_path,
        remove_path_quietly,
        write_text_atomic,
    )
    from kls_fusion.live.engine import LiveEngine
    from kls_fusion.types import FAIL
    from msg_adapters.common import SkippedMessage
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
    events: list[str] = []
    last_log = [0]
    skipped: dict[str, list[Any]] = {tp.imu: [], tp.gnss: [], tp.frame_angle: []}
    unusable_imu_t_ns: list[int] = []

    with ExitStack() as stack, BagReader(bag) as reader:
        imu_info = reader.require(tp.imu, "sensor_msgs/msg/Imu")
        gnss_info = reader.require(tp.gnss, "sensor_msgs/msg/NavSatFix")
        for topic, info in ((tp.imu, imu_info), (tp.gnss, gnss_info)):
            if info.count == 0:
                raise DataError(f"bag {bag}: topic {topic} has 0 messages; the live engine needs IMU and GNSS "
                                "(check topics.imu / topics.gnss in the config)")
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

        seen = dict.fromkeys(names, 0)  # messages of each topic read so far

        def left_out(topic: str, index: int, t_ns: int | None, reason: str) -> None:
            skipped[topic].append(SkippedMessage(index, t_ns, reason))

        def feed(buf: list[tuple[str, int, Any]]) -> None:
            if not buf:
                return
            imu_raw = [b[2] for b in buf if b[0] == tp.imu]
            enc_raw = [b[2] for b in buf if b[0] == tp.frame_angle]
            imu, usable, malformed = None, np.zeros(0, dtype=bool), set()
            if imu_raw:  # the rules of process: malformed messages and unusable samples left out, counted
                sk: list[SkippedMessage] = []
                imu = imu_from_raw(imu_raw, topic=tp.imu, first_index=seen[tp.imu], skipped=sk)
                malformed = {m.index - seen[tp.imu] for m in sk}
                skipped[tp.imu] += sk
                usable = usable_imu(imu, cfg)
                unusable_imu_t_ns.extend(imu.t_ns[~usable].tolist())
            enc = None
            if enc_raw:
                sk = []
                enc = frame_angles_from_raw(enc_raw, tp.frame_joint_name, topic=tp.frame_angle, allow_missing=True,
                                            first_index=seen[tp.frame_angle], skipped=sk)
                if len(enc) != len(enc_raw):  # some messages without the joint or malformed: map one by one
                    enc = None
            k_imu = i_imu = i_enc = 0
            a0 = time.perf_counter()
            for topic, t_log, raw in buf:
                index = seen[topic]
                seen[topic] += 1
                if topic == tp.imu:
                    assert imu is not None
                    k, k_imu = k_imu, k_imu + 1
                    if k in malformed:
                        continue
                    j, i_imu = i_imu, i_imu + 1
                    if not usable[j]:
                        continue
                    a = time.perf_counter()
                    pose = engine.add_imu(int(imu.t_ns[j]), imu.gyro[j], imu.accel[j])
                    per_imu.append(time.perf_counter() - a)
                    engine.update()
                    if pose is not None and pose.t_ns > last_t[0]:
                        last_t[0] = pose.t_ns
                        tum.write(pose.t_ns, pose.p, pose.q)
                elif topic == tp.gnss:
                    try:
                        msg = reader.deserialize(raw, "sensor_msgs/msg/NavSatFix", topic=topic, t_ns=t_log)
                    except MessageError as exc:
                        left_out(topic, index, None, str(exc))
                        continue
                    sk = []
                    fix = gnss_from_msgs([msg], topic=topic, first_index=index, skipped=sk)
                    skipped[topic] += sk
                    if len(fix):
                        engine.add_gnss(fix)
                else:
                    if enc is not None:
                        engine.add_frame_angles(enc.select(slice(i_enc, i_enc + 1)))
                        i_enc += 1
                        continue
                    try:
                        msg = reader.deserialize(raw, "sensor_msgs/msg/JointState", topic=topic, t_ns=t_log)
                        fa = frame_angles_from_msgs([msg], tp.frame_joint_name, topic=topic, allow_missing=True)
                    except MessageError as exc:
                        left_out(topic, index, None, str(exc))
                        continue
                    if len(fa):
                        engine.add_frame_angles(fa)
            engine_s[0] += time.perf_counter() - a0
            keyframes.extend(engine.drain_keyframe_log())
            while engine.events:
                text = engine.events.popleft()
                events.append(text)
                print(f"kls-fusion replay: warning: {text}", file=sys.stderr)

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
        t0 = first_log[0] if first_log else 0
        inputs_report: dict[str, Any] = {}
        for topic in names:
            if skipped[topic]:
                text = describe_skipped(topic, skipped[topic], None, seen[topic])
                events.append(text)
                print(f"kls-fusion replay: warning: {text}", file=sys.stderr)
                inputs_report[topic] = {"messages": seen[topic], "left_out": len(skipped[topic]),
                                        "first": [{"index": m.index, "reason": m.reason} for m in skipped[topic][:20]]}
        if unusable_imu_t_ns:
            text = describe_dropped(tp.imu, "samples unusable (non-finite or saturated) and dropped",
                                    np.asarray(unusable_imu_t_ns), t0, seen[tp.imu])
            events.append(text)
            print(f"kls-fusion replay: warning: {text}", file=sys.stderr)
            inputs_report.setdefault(tp.imu, {})["unusable_samples"] = len(unusable_imu_t_ns)
        report = _report(bag, engine, tum.n, per_imu, keyframes, engine_s[0], wall0, cpu0, first_log, last_log[0],
                         events)
        report["inputs"] = inputs_report
        checks = replay_checks(engine, tum.n)
        report["checks"] = [c.to_dict() for c in checks]
        report["quality"] = verdict(checks)
        write_text_atomic(out / "replay.json", json_safe.dumps(report, indent=2, default=str))
    for topic in names:  # the same refusal as process, after everything is written
        check_bad_fraction(topic, len(skipped[topic]) + (len(unusable_imu_t_ns) if topic == tp.imu else 0),
                           seen[topic], cfg)
    failed = [c for c in checks if c.status == FAIL]
    if check and failed:
        raise QualityError("; ".join(f"{c.name}: {c.reason}" for c in failed)
                           + f" ({tum.n} poses in {out / 'trajectory.tum'}, report in {out / 'replay.json'})")
    return report


def _report(bag: str | Path, engine: Any, poses: int, per_imu: array, keyframes: list[Any], engine_s: float,
            wall0: float, cpu0: float, first_log: list[int], last_log: int, events: list[str]) -> dict[str, Any]:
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
        "resets": len(engine.time_jumps),
        "time_jumps": engine.time_jumps,
        "events": events,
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
    from kls_fusion.evaluation.quality import format_verdict

    print(format_verdict(rep["quality"]))
    return 0
