"""The DDS transport (ROS 2 wire format) in-process, and end to end in separate processes:
player -> fusion node -> scored /kls/odometry; player -> recorder -> message-by-message
comparison; a recorder killed hard -> `kls-fusion repair`.  Loopback only, bounded by timeouts."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cyclonedds")

from kls_fusion.config import dump_config, replace  # noqa: E402
from kls_fusion.live.feed import pose_errors  # noqa: E402
from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize, write_bag  # noqa: E402
from kls_fusion.transport.dds_transport import DdsTransport, _TypeBuilder, dds_topic_name, dds_type_name  # noqa: E402
from kls_fusion.types import PoseSamples  # noqa: E402
from msg_adapters.typesys import jazzy_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
LOOPBACK = (
    "<CycloneDDS><Domain id='any'><General><Interfaces><NetworkInterface address='127.0.0.1'/></Interfaces>"
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    "<MaxAutoParticipantIndex>60</MaxAutoParticipantIndex><Peers><Peer address='127.0.0.1'/></Peers>"
    "</Discovery></Domain></CycloneDDS>"
)


@pytest.fixture()
def dds_env(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """A fresh domain on loopback for this test (other tests may run DDS at the same time)."""
    domain = str(random.randint(100, 230))
    monkeypatch.setenv("CYCLONEDDS_URI", LOOPBACK)
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_names_follow_rmw_cyclonedds() -> None:
    assert dds_topic_name("/imu/data") == "rt/imu/data"
    assert dds_type_name("sensor_msgs/msg/Imu") == "sensor_msgs::msg::dds_::Imu_"


@pytest.mark.parametrize("msgtype", ["geometry_msgs/msg/Vector3", "sensor_msgs/msg/JointState",
                                     "diagnostic_msgs/msg/KeyValue"])
def test_dynamic_idl_types_serialize_like_rosbags(msgtype: str) -> None:
    ts = jazzy_typestore()
    cls = _TypeBuilder(ts).build(msgtype)
    assert cls.__idl_typename__ == dds_type_name(msgtype)
    if msgtype.endswith("Vector3"):
        ours, ref = cls(x=1.5, y=-2.0, z=3.25), ts.types[msgtype](x=1.5, y=-2.0, z=3.25)
    elif msgtype.endswith("KeyValue"):
        ours, ref = cls(key="rate", value="400.0"), ts.types[msgtype](key="rate", value="400.0")
    else:
        hd, tm = _TypeBuilder(ts).build("std_msgs/msg/Header"), _TypeBuilder(ts).build("builtin_interfaces/msg/Time")
        ours = cls(header=hd(stamp=tm(sec=3, nanosec=9), frame_id="base"), name=["frame"], position=[0.5],
                   velocity=[2.6], effort=[])
        T = ts.types
        ref = T[msgtype](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=9),
                                                          frame_id="base"), name=["frame"],
                         position=np.array([0.5]), velocity=np.array([2.6]), effort=np.array([], dtype=float))
    assert ours.serialize() == bytes(ts.serialize_cdr(ref, msgtype))


def test_typed_and_raw_round_trip_between_participants(dds_env: dict[str, str]) -> None:
    run = synthesize(SyntheticSettings(duration_s=1.0))
    from kls_fusion.types import Scan
    from msg_adapters.pointcloud2 import scan_to_msg

    a, b = DdsTransport(), DdsTransport()
    try:
        got, raw = [], []
        b.create_subscription("/scanner/points", "sensor_msgs/msg/PointCloud2", got.append)
        b.create_subscription("/scanner/points", "sensor_msgs/msg/PointCloud2", raw.append, raw=True)
        ticks = []
        b.create_timer(0.05, lambda: ticks.append(time.monotonic()))
        pub = a.create_publisher("/scanner/points", "sensor_msgs/msg/PointCloud2")
        assert a.wait_for_subscribers(pub, 2, timeout_s=10.0)
        rng = np.random.default_rng(0)
        msgs = []
        for k in range(5):
            scan = Scan(t_ns=run.imu.t_ns[k] + np.arange(5000, dtype=np.int64), xyz=rng.normal(size=(5000, 3)),
                        intensity=rng.random(5000).astype(np.float32), stamp_ns=int(run.imu.t_ns[k]))
            msgs.append(scan_to_msg(scan))
            pub.publish(msgs[-1])
        end = time.monotonic() + 10.0
        while (len(got) < 5 or len(raw) < 5) and time.monotonic() < end:
            b.spin_once(0.05)
        ts = jazzy_typestore()
        assert [bytes(r)[: len(ts.serialize_cdr(m, "sensor_msgs/msg/PointCloud2"))] for r, m in zip(raw, msgs)] == \
            [bytes(ts.serialize_cdr(m, "sensor_msgs/msg/PointCloud2")) for m in msgs]
        assert [np.array_equal(g.data, m.data) for g, m in zip(got, msgs)] == [True] * 5
        end = time.monotonic() + 5.0
        while len(ticks) < 3 and time.monotonic() < end:
            b.spin_once(0.05)
        assert len(ticks) >= 3 and 0.03 < np.median(np.diff(ticks)) < 0.2  # the 50 ms timer
    finally:
        a.shutdown()
        b.shutdown()


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "kls_fusion", *args], env=env, cwd=str(ROOT),
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return -999


def test_end_to_end_player_fusion_node_and_recorders(tmp_path: Path, dds_env: dict[str, str]) -> None:
    run = synthesize(SyntheticSettings(duration_s=10.0, seed=9, initial_yaw_deg=130.0))
    bag = tmp_path / "bag"
    write_bag(run, str(bag), points_hz=5.0, points_per_message=2000)
    cfg = replace(run.config, recorder={"reliable": True, "flush_interval_s": 0.25, "min_free_space_mb": 1.0})
    cfg_path = tmp_path / "config.yaml"
    dump_config(cfg, cfg_path)
    procs = []
    try:
        fusion = _spawn(["node", "fusion", "--transport", "dds", "--config", str(cfg_path)], dds_env,
                        tmp_path / "fusion.log")
        rec = _spawn(["node", "recorder", "--transport", "dds", "--config", str(cfg_path), "--out",
                      str(tmp_path / "rec")], dds_env, tmp_path / "rec.log")
        killed = _spawn(["node", "recorder", "--transport", "dds", "--config", str(cfg_path), "--out",
                         str(tmp_path / "killed")], dds_env, tmp_path / "killed.log")
        procs += [fusion, rec, killed]
        scorer = DdsTransport()
        odom = []
        from kls_fusion.transport.base import QosProfile

        scorer.create_subscription("/kls/odometry", "nav_msgs/msg/Odometry", odom.append, QosProfile("reliable", 5000))
        diags = []
        scorer.create_subscription("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diags.append)
        # wait until the three nodes are up (their /diagnostics arrive), then play in real time
        end = time.monotonic() + 60.0
        while time.monotonic() < end and len({s.name for d in diags for s in d.status}) < 3:
            scorer.spin_once(0.1)
        assert len({s.name for d in diags for s in d.status}) >= 3, (tmp_path / "fusion.log").read_text()
        player = _spawn(["play", str(bag), "--transport", "dds", "--rate", "1", "--start-delay", "1.5"], dds_env,
                        tmp_path / "play.log")
        procs.append(player)
        t_kill = time.monotonic() + 1.5 + 5.0  # about 5 s of bag time into the 10 s playback
        killed_rc = None
        while player.poll() is None and time.monotonic() < end + 60.0:
            scorer.spin_once(0.05)
            if killed_rc is None and time.monotonic() > t_kill:
                killed.kill()  # SIGKILL: no clean close
                killed_rc = killed.wait(timeout=10)
        assert player.returncode == 0, (tmp_path / "play.log").read_text()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            scorer.spin_once(0.05)
        scorer.shutdown()
        assert _stop(fusion) == 0
        assert _stop(rec) == 0

        # fusion node: odometry of the whole run after alignment, accurate against the truth
        # (a pose per IMU sample once aligned after ~4 s; a loaded machine may drop a few)
        assert len(odom) > 0.45 * len(run.imu), (tmp_path / "fusion.log").read_text()
        t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in odom], dtype=np.int64)
        p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odom])
        q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                       m.pose.pose.orientation.w] for m in odom])
        order = np.argsort(t, kind="stable")
        err, _ = pose_errors(PoseSamples(t_ns=t[order], p=p[order], q=q[order]), run.truth_at(t[order]))
        assert np.sqrt(np.mean(err**2)) < 0.06

        # recorder: every message of the source, byte-identical, per topic in order
        from kls_fusion.io.bags import BagReader

        def by_topic(path: Path) -> dict[str, list[bytes]]:
            out: dict[str, list[bytes]] = {}
            with BagReader(path) as r:
                for topic, _, raw, _ in r.raw_messages():
                    out.setdefault(topic, []).append(bytes(raw))
            return out

        source = by_topic(bag)
        splits = sorted((tmp_path / "rec").glob("kls_*/split_*"))
        recorded: dict[str, list[bytes]] = {}
        for s in splits:
            for topic, msgs in by_topic(s).items():
                recorded.setdefault(topic, []).extend(msgs)
        trimmed = {k: [m[: len(ref)] for m, ref in zip(v, source[k])] for k, v in recorded.items()}
        assert {k: len(v) for k, v in recorded.items()} == {k: len(v) for k, v in source.items()}
        assert trimmed == source  # (payloads may carry up to 3 bytes of DDS alignment padding)

        # the recorder killed with SIGKILL: repair gives back the first part of the source
        split = sorted((tmp_path / "killed").glob("kls_*/split_*"))[-1]
        assert not (split / "metadata.yaml").exists()
        rep = subprocess.run([sys.executable, "-m", "kls_fusion", "repair", str(split)], env=dds_env,
                             cwd=str(ROOT), capture_output=True, text=True, timeout=60)
        assert rep.returncode == 0, rep.stderr
        salvaged = by_topic(split)
        assert 0.2 * len(source["/imu/data"]) < len(salvaged["/imu/data"]) < len(source["/imu/data"])
        for topic, msgs in salvaged.items():
            assert [m[: len(r)] for m, r in zip(msgs, source[topic])] == source[topic][: len(msgs)]
    finally:
        for p_ in procs:
            _stop(p_, signal.SIGKILL, 5.0)
