"""The DDS transport (ROS 2 wire format) in-process, and end to end in separate processes:
player (the bag twice) -> fusion node -> scored /kls/odometry, /tf, /tf_static; player ->
recorder -> message-by-message comparison; a recorder killed hard -> `kls-fusion repair`.
Loopback only, bounded by timeouts."""
from __future__ import annotations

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
from kls_fusion.transport.processes import loopback_env, spawn_cli, stop  # noqa: E402
from kls_fusion.types import PoseSamples  # noqa: E402
from msg_adapters.typesys import jazzy_typestore  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def dds_env(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    """A fresh domain on loopback for this test (other tests may run DDS at the same time)."""
    env = loopback_env(pythonpath=ROOT)
    for key in ("CYCLONEDDS_URI", "ROS_DOMAIN_ID"):
        monkeypatch.setenv(key, env[key])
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
        assert a.wait_for_subscribers(pub, 2, timeout_s=30.0)
        rng = np.random.default_rng(0)
        msgs = []
        for k in range(5):
            scan = Scan(t_ns=run.imu.t_ns[k] + np.arange(5000, dtype=np.int64), xyz=rng.normal(size=(5000, 3)),
                        intensity=rng.random(5000).astype(np.float32), stamp_ns=int(run.imu.t_ns[k]))
            msgs.append(scan_to_msg(scan))
            pub.publish(msgs[-1])
        end = time.monotonic() + 30.0
        while (len(got) < 5 or len(raw) < 5) and time.monotonic() < end:
            b.spin_once(0.05)
        ts = jazzy_typestore()
        assert [bytes(r)[: len(ts.serialize_cdr(m, "sensor_msgs/msg/PointCloud2"))] for r, m in zip(raw, msgs)] == \
            [bytes(ts.serialize_cdr(m, "sensor_msgs/msg/PointCloud2")) for m in msgs]
        assert [np.array_equal(g.data, m.data) for g, m in zip(got, msgs)] == [True] * 5
        n0 = len(ticks)
        end = time.monotonic() + 20.0
        while len(ticks) < n0 + 6 and time.monotonic() < end:
            b.spin_once(0.05)
        # the 50 ms timer (a loaded machine stretches some periods, never shortens them)
        assert len(ticks) >= n0 + 6 and 0.045 < np.median(np.diff(ticks[n0:])) < 0.5
    finally:
        a.shutdown()
        b.shutdown()


def _spawn(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    return spawn_cli(args, env, log, cwd=ROOT)


def _stamp(m) -> int:  # noqa: ANN001
    return m.header.stamp.sec * 10**9 + m.header.stamp.nanosec


def test_end_to_end_player_fusion_node_and_recorders(tmp_path: Path, dds_env: dict[str, str]) -> None:
    """The bag played twice (``play --loop 2``) into running nodes: Odometry both times; an independent
    subscriber sees the REP-105 tree, the latched static transforms and the covariances; the recorder's
    one bag holds every message of both passes; a recorder killed hard is repaired."""
    run = synthesize(SyntheticSettings(duration_s=10.0, seed=9, initial_yaw_deg=130.0))
    bag = tmp_path / "bag"
    write_bag(run, str(bag), points_hz=5.0, points_per_message=2000)
    cfg = replace(run.config, recorder={"reliable": True, "flush_interval_s": 0.25, "min_free_space_mb": 1.0,
                                        "split.size_mb": 2.0})
    cfg_path = tmp_path / "config.yaml"
    dump_config(cfg, cfg_path)
    # the sensor subscriptions of the fusion node reliable through the params file's qos_overrides (a
    # loaded 2-core machine drops best-effort loopback samples: measured gaps of 0.5 s in the IMU)
    import yaml

    data = yaml.safe_load(cfg_path.read_text())
    # and deep enough to hold the whole run while the node catches up (nothing lost, only late)
    data["kls_fusion"]["ros__parameters"]["qos_overrides"] = {
        t: {"subscription": {"reliability": "reliable", "depth": 20000}}
        for t in ("/imu/data", "/gnss/fix", "/scanner/frame_angle")}
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    procs = []
    try:
        fusion = _spawn(["node", "fusion", "--transport", "dds", "--config", str(cfg_path)], dds_env,
                        tmp_path / "fusion.log")
        rec = _spawn(["node", "recorder", "--transport", "dds", "--config", str(cfg_path), "--out",
                      str(tmp_path / "rec")], dds_env, tmp_path / "rec.log")
        killed = _spawn(["node", "recorder", "--transport", "dds", "--config", str(cfg_path), "--out",
                         str(tmp_path / "killed")], dds_env, tmp_path / "killed.log")
        procs += [fusion, rec, killed]
        scorer = DdsTransport(node_name="scorer")
        odom: list = []
        from kls_fusion.transport.base import LATCHED_QOS, QosProfile

        scorer.create_subscription("/kls/odometry", "nav_msgs/msg/Odometry", odom.append, QosProfile("reliable", 5000))
        diags: list = []
        scorer.create_subscription("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diags.append)
        tfs: list = []
        scorer.create_subscription("/tf", "tf2_msgs/msg/TFMessage", tfs.append, QosProfile("reliable", 2000))
        # wait until the three nodes are up (their /diagnostics arrive), then play in real time
        end = time.monotonic() + 90.0
        while time.monotonic() < end and len({s.name for d in diags for s in d.status}) < 3:
            scorer.spin_once(0.1)
        assert len({s.name for d in diags for s in d.status}) >= 3, (tmp_path / "fusion.log").read_text()
        static: list = []  # subscribed after the node published it: transient local delivers it late
        scorer.create_subscription("/tf_static", "tf2_msgs/msg/TFMessage", static.append, LATCHED_QOS)
        player = _spawn(["play", str(bag), "--transport", "dds", "--rate", "1", "--start-delay", "1.5", "--loop",
                         "2"], dds_env, tmp_path / "play.log")
        procs.append(player)
        imu_seen = [0]
        scorer.create_subscription("/imu/data", "sensor_msgs/msg/Imu", lambda _d: imu_seen.__setitem__(0, imu_seen[0] + 1),
                                   QosProfile("reliable", 5000), raw=True)
        killed_rc = None
        while player.poll() is None and time.monotonic() < end + 120.0:
            scorer.spin_once(0.05)
            if killed_rc is None and imu_seen[0] >= len(run.imu) // 2:  # 5 s of bag time into the first pass
                killed.kill()  # SIGKILL: no clean close
                killed_rc = killed.wait(timeout=10)
        assert player.returncode == 0, (tmp_path / "play.log").read_text()
        # the node may lag on a loaded machine: wait until its odometry has stopped for 3 s
        quiet, n_seen, t_stop = time.monotonic(), len(odom), time.monotonic() + 180.0
        while time.monotonic() - quiet < 3.0 and time.monotonic() < t_stop:
            scorer.spin_once(0.05)
            if len(odom) != n_seen:
                quiet, n_seen = time.monotonic(), len(odom)
        scorer.shutdown()
        assert stop(fusion) == 0
        assert stop(rec) == 0
        log = (tmp_path / "fusion.log").read_text()

        # fusion node: odometry in both passes (the clock and stamps go back 10 s between them: reset, WARN)
        t = np.array([_stamp(m) for m in odom], dtype=np.int64)
        back = np.flatnonzero(np.diff(t) < -10**9)
        assert len(back) == 1, log
        passes = [slice(0, back[0] + 1), slice(back[0] + 1, None)]
        for part in passes:
            sel = odom[part]
            # a pose per IMU sample once aligned after ~4 s; a loaded machine may drop a few
            assert len(sel) > 0.4 * len(run.imu), log
        assert "[INFO]" in log and "[kls_fusion]: kls_fusion: inputs imu /imu/data (queue" in log
        assert any(line.startswith("[WARN]") and "jumped back" in line for line in log.splitlines()), log
        assert log.count("kls_fusion: aligned") >= 2, log
        # REP-105: base_link in map, base_link -> imu from the head angle; scored as imu poses against the truth
        from kls_fusion.geometry import so3
        from kls_fusion.sim.analytic_run import head_angle

        sel = odom[passes[1]]
        assert {m.header.frame_id for m in sel} == {"map"} and {m.child_frame_id for m in sel} == {"base_link"}
        tt = np.array([_stamp(m) for m in sel], dtype=np.int64)
        p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in sel])
        q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                       m.pose.pose.orientation.w] for m in sel])
        theta = head_angle(run.settings, (tt - run.settings.start_ns) / 1e9)
        Rz = so3.euler_zyx_to_matrix(np.zeros_like(theta), np.zeros_like(theta), theta)
        q_imu = so3.matrix_to_quat(so3.quat_to_matrix(q) @ Rz)
        order = np.argsort(tt, kind="stable")
        err, _ = pose_errors(PoseSamples(t_ns=tt[order], p=p[order], q=q_imu[order]), run.truth_at(tt[order]))
        assert np.sqrt(np.mean(err**2)) < 0.06
        cov = np.array(sel[-1].pose.covariance).reshape(6, 6)
        tcov = np.array(sel[-1].twist.covariance).reshape(6, 6)
        assert np.all(np.diag(cov) > 0) and np.all(np.diag(tcov) > 0) and np.allclose(tcov, tcov.T)
        edges = {(x.header.frame_id, x.child_frame_id) for m in tfs for x in m.transforms}
        assert edges == {("map", "odom"), ("odom", "base_link"), ("base_link", "imu")}
        assert static and {(x.header.frame_id, x.child_frame_id) for x in static[-1].transforms} == {
            ("imu", "scanner"), ("imu", "gnss")}

        # recorder: one bag of several files, every message of both passes, byte-identical, per topic in order
        from kls_fusion.io.bags import BagReader

        def by_topic(path: Path) -> dict[str, list[bytes]]:
            out: dict[str, list[bytes]] = {}
            with BagReader(path) as r:
                for topic, _, raw, _ in r.raw_messages():
                    out.setdefault(topic, []).append(bytes(raw))
            return out

        source = by_topic(bag)
        (session,) = sorted((tmp_path / "rec").glob("kls_*"))
        assert len(list(session.glob("*.mcap"))) >= 2 and (session / "metadata.yaml").exists()
        recorded = by_topic(session)
        twice = {k: v + v for k, v in source.items()}
        trimmed = {k: [m[: len(ref)] for m, ref in zip(v, twice[k])] for k, v in recorded.items()}
        assert {k: len(v) for k, v in recorded.items()} == {k: len(v) for k, v in twice.items()}
        assert trimmed == twice  # (payloads may carry up to 3 bytes of DDS alignment padding)

        # the recorder killed with SIGKILL: repair gives back the first part of the source
        (ksession,) = sorted((tmp_path / "killed").glob("kls_*"))
        rep = subprocess.run([sys.executable, "-m", "kls_fusion", "repair", str(ksession)], env=dds_env,
                             cwd=str(ROOT), capture_output=True, text=True, timeout=60)
        assert rep.returncode == 0, rep.stderr
        salvaged = by_topic(ksession)
        assert 0.2 * len(source["/imu/data"]) < len(salvaged["/imu/data"]) < len(source["/imu/data"])
        for topic, msgs in salvaged.items():
            assert [m[: len(r)] for m, r in zip(msgs, source[topic])] == source[topic][: len(msgs)]
    finally:
        for p_ in procs:
            stop(p_, signal.SIGKILL, 5.0)


def test_discovery_environment_becomes_cyclone_configuration() -> None:
    from kls_fusion.transport.dds_transport import TransportError, discovery_config

    assert discovery_config({}) is None  # SUBNET: Cyclone's multicast discovery as is
    local = discovery_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": "10.0.0.2; robot"})
    assert "<AllowMulticast>false</AllowMulticast>" in local and '<Peer address="localhost"/>' in local
    assert '<Peer address="10.0.0.2"/>' in local and '<Peer address="robot"/>' in local
    off = discovery_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF", "ROS_STATIC_PEERS": "10.0.0.2"})
    assert "<Peers></Peers>" in off and "AllowMulticast>false" in off
    subnet = discovery_config({"ROS_STATIC_PEERS": "10.0.0.2"})
    assert '<Peer address="10.0.0.2"/>' in subnet and "AllowMulticast" not in subnet
    assert discovery_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"}) is None
    with pytest.raises(TransportError, match="ROS_AUTOMATIC_DISCOVERY_RANGE"):
        discovery_config({"ROS_AUTOMATIC_DISCOVERY_RANGE": "everywhere"})


def test_xcdr2_decoded_other_encapsulations_refused_type_hash_and_graph_info(dds_env: dict[str, str]) -> None:
    from cyclonedds.core import Policy
    from cyclonedds.qos import Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from kls_fusion.transport.base import LATCHED_QOS
    from kls_fusion.transport.dds_transport import DISCOVERY_TOPIC, DISCOVERY_TYPE, _to_idl
    from msg_adapters.imu import imu_to_msgs

    run = synthesize(SyntheticSettings(duration_s=0.1))
    ts = jazzy_typestore()
    msgs = imu_to_msgs(run.imu.select(slice(0, 3)), frame_id="imu_link")
    a, b = DdsTransport(node_name="player"), DdsTransport(node_name="kls_fusion", namespace="/field")
    try:
        raw, typed = [], []
        b.create_subscription("/imu/data", "sensor_msgs/msg/Imu", raw.append, raw=True)
        b.create_subscription("/imu/data", "sensor_msgs/msg/Imu", typed.append)
        pub = a.create_publisher("/imu/data", "sensor_msgs/msg/Imu")
        assert a.wait_for_subscribers(pub, 2, timeout_s=10.0)
        builder = _TypeBuilder(ts)
        x2 = [_to_idl(builder, "sensor_msgs/msg/Imu", m) for m in msgs]
        pub.publish_raw(x2[0].__idl__.serialize(x2[0], use_version_2=True))  # XCDR2 little endian
        pub.publish(msgs[1])
        end = time.monotonic() + 10.0
        while len(raw) < 2 and time.monotonic() < end:
            b.spin_once(0.05)
        expect = [bytes(ts.serialize_cdr(m, "sensor_msgs/msg/Imu")) for m in (msgs[0], msgs[1])]
        assert [bytes(r)[: len(e)] for r, e in zip(raw, expect)] == expect  # XCDR1 for the XCDR2 sample too
        assert len(typed) == 2 and typed[0].header.frame_id == "imu_link"
        assert b.refused == {}
        # Cyclone's writers refuse parameter-list data; a remote one that sends it is refused here
        assert b.to_xcdr1(b"\x00\x03\x00\x00" + bytes(40), "sensor_msgs/msg/Imu", "/imu/data") is None
        assert b.to_xcdr1(b"\x00\x07\x00\x00" + bytes(3), "sensor_msgs/msg/Imu", "/imu/data") is None  # bad XCDR2
        assert b.refused == {"/imu/data": 2}
        # USER_DATA typehash as rmw_cyclonedds sets it
        rd = b._subs[0].reader
        matched = [rd.get_matched_publication_data(h) for h in rd.get_matched_publications()]
        assert any(bytes(e.qos[Policy.Userdata].data).startswith(b"typehash=RIHS01_") for e in matched)
        assert b.offered_qos("/imu/data")[0].reliability == "reliable"
        # ros_discovery_info names the node and its readers
        topic = Topic(a._dp, DISCOVERY_TOPIC, _TypeBuilder(ts).build(DISCOVERY_TYPE))
        reader = DataReader(a._dp, topic, qos=Qos(Policy.Reliability.Reliable(0), Policy.Durability.TransientLocal,
                                                  Policy.History.KeepLast(5)))
        nodes = {}
        end = time.monotonic() + 10.0
        while "kls_fusion" not in nodes and time.monotonic() < end:
            for s in reader.take(N=50):
                info = ts.deserialize_cdr(s.__dict__["_kls_raw"], DISCOVERY_TYPE)
                for n in info.node_entities_info_seq:
                    nodes[n.node_name] = n
            time.sleep(0.05)
        assert nodes["kls_fusion"].node_namespace == "/field" and len(nodes["kls_fusion"].reader_gid_seq) == 2
        gid = bytes(nodes["kls_fusion"].reader_gid_seq[0].data)
        assert gid == b._subs[0].reader.guid.bytes
        _ = LATCHED_QOS
    finally:
        a.shutdown()
        b.shutdown()


def test_services_answer_over_dds_like_rmw_cyclonedds(dds_env: dict[str, str]) -> None:
    """A client as rmw_cyclonedds makes one: a request with its header on rq/...Request, the reply with the
    same header on rr/...Reply."""
    import struct

    from cyclonedds.core import Policy
    from cyclonedds.pub import DataWriter
    from cyclonedds.qos import Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from kls_fusion.transport.services import TRIGGER, default_message

    server, client = DdsTransport(node_name="kls_fusion"), DdsTransport(node_name="client")
    try:
        calls = []

        def on_reset(req, resp):  # noqa: ANN001, ANN202
            calls.append(req)
            resp.success, resp.message = True, "reset"
            return resp

        server.create_service("~/reset", TRIGGER, on_reset)
        b = client._builder
        req_cls = b.build(TRIGGER + "_Request", dds_name="std_srvs::srv::dds_::Trigger_Request_", header=True)
        resp_cls = b.build(TRIGGER + "_Response", dds_name="std_srvs::srv::dds_::Trigger_Response_", header=True)
        qos = Qos(Policy.Reliability.Reliable(int(1e8)), Policy.History.KeepLast(10))
        writer = DataWriter(client._dp, Topic(client._dp, "rq/kls_fusion/resetRequest", req_cls), qos=qos)
        reader = DataReader(client._dp, Topic(client._dp, "rr/kls_fusion/resetReply", resp_cls), qos=qos)
        end = time.monotonic() + 10.0
        while not writer.get_matched_subscriptions() and time.monotonic() < end:
            time.sleep(0.02)
        body = bytes(client._ts.serialize_cdr(default_message(client._ts, TRIGGER + "_Request"), TRIGGER + "_Request"))
        header = struct.pack("<Qq", 0x1234_5678_9ABC_DEF0, 7)
        writer.write(req_cls.wrap(body[:4] + header + body[4:]))
        replies = []
        end = time.monotonic() + 10.0
        while not replies and time.monotonic() < end:
            server.spin_once(0.05)
            replies += reader.take(N=5)
        assert len(calls) == 1 and replies
        raw = replies[0].__dict__["_kls_raw"]
        assert raw[4:20] == header
        resp = client._ts.deserialize_cdr(raw[:4] + raw[20:], TRIGGER + "_Response")
        assert resp.success and resp.message == "reset"
    finally:
        server.shutdown()
        client.shutdown()
