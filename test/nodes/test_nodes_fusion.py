"""The fusion node's logic over the in-memory transport: outputs, frames, covariance, health."""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.live.feed import pose_errors
from kls_fusion.nodes.fusion_node import FusionNode, imu_from_cdr
from kls_fusion.sim.analytic_run import SyntheticRun, SyntheticSettings, head_angle, synthesize
from kls_fusion.transport.memory_transport import MemoryTransport
from kls_fusion.types import PoseSamples
from msg_adapters.imu import imu_to_msgs
from msg_adapters.joint_state import frame_angles_to_msgs
from msg_adapters.navsatfix import gnss_to_msgs
from msg_adapters.typesys import jazzy_typestore


@lru_cache(maxsize=1)
def _run() -> SyntheticRun:
    return synthesize(SyntheticSettings(duration_s=14.0, seed=11, initial_yaw_deg=-80.0))


def _drive(node_tr: MemoryTransport, run: SyntheticRun) -> None:
    ts = jazzy_typestore()
    events = []
    for t, m in zip(run.imu.t_ns.tolist(), imu_to_msgs(run.imu)):
        events.append((t, 0, "/imu/data", ts.serialize_cdr(m, "sensor_msgs/msg/Imu")))
    for t, m in zip(run.gnss.t_ns.tolist(), gnss_to_msgs(run.gnss)):
        events.append((t + 60_000_000, 2, "/gnss/fix", ts.serialize_cdr(m, "sensor_msgs/msg/NavSatFix")))
    for t, m in zip(run.frame_angles.t_ns.tolist(), frame_angles_to_msgs(run.frame_angles)):
        events.append((t, 1, "/scanner/frame_angle", ts.serialize_cdr(m, "sensor_msgs/msg/JointState")))
    events.sort(key=lambda e: (e[0], e[1]))
    pubs = {}
    for topic, msgtype in (("/imu/data", "sensor_msgs/msg/Imu"), ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
                           ("/scanner/frame_angle", "sensor_msgs/msg/JointState")):
        pubs[topic] = node_tr.create_publisher(topic, msgtype)
    for t, _, topic, raw in events:
        node_tr.set_time_ns(t)
        pubs[topic].publish_raw(raw)
        node_tr.spin_once()


def test_imu_cdr_decoder_matches_the_typestore() -> None:
    run = _run()
    ts = jazzy_typestore()
    for m, t, g, a in zip(imu_to_msgs(run.imu.select(slice(0, 5)), frame_id="imu_link"), run.imu.t_ns, run.imu.gyro,
                          run.imu.accel):
        for little in (True, False):
            raw = ts.serialize_cdr(m, "sensor_msgs/msg/Imu", little_endian=little)
            t_ns, gyro, accel = imu_from_cdr(raw)
            assert t_ns == t and np.array_equal(gyro, g) and np.array_equal(accel, a)


def test_fusion_node_publishes_odometry_tf_path_diagnostics() -> None:
    run = _run()
    tr = MemoryTransport()
    tr.keep = False
    node = FusionNode(tr, run.config)
    tr.keep = True
    _drive(tr, run)
    ts = tr.ts
    odom = [ts.deserialize_cdr(d, "nav_msgs/msg/Odometry") for _, d in tr.published["/kls/odometry"]]
    assert len(odom) > 0.7 * len(run.imu)  # one per IMU sample once aligned
    # REP-105: Odometry of base_link (the vehicle, not the spinning head) in map
    assert {m.header.frame_id for m in odom} == {"map"} and {m.child_frame_id for m in odom} == {"base_link"}
    t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in odom], dtype=np.int64)
    p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odom])
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                   m.pose.pose.orientation.w] for m in odom])
    # base_link -> imu from the true head angle turns the base poses back into imu poses: scored against the truth
    theta = head_angle(run.settings, (t - run.settings.start_ns) / 1e9)
    R_base = so3.quat_to_matrix(q)
    Rz = np.stack([so3.euler_zyx_to_matrix(np.zeros(()), np.zeros(()), np.asarray(a)) for a in theta])
    q_imu = so3.matrix_to_quat(R_base @ Rz)
    err, _ = pose_errors(PoseSamples(t_ns=t, p=p, q=q_imu), run.truth_at(t))
    assert np.sqrt(np.mean(err[len(err) // 2:] ** 2)) < 0.05
    cov = np.array(odom[-1].pose.covariance).reshape(6, 6)
    # ROS order: position (cm^2-level) first, rotation (small) last, symmetric positive definite
    assert 1e-6 < cov[0, 0] < 1e-2 and cov[5, 5] < 1e-3 and np.allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # twist in base_link: |v| equals the map speed; the base turns slowly (the head's 150 deg/s is not in it)
    v_body = np.array([odom[-1].twist.twist.linear.x, odom[-1].twist.twist.linear.y, odom[-1].twist.twist.linear.z])
    assert abs(np.linalg.norm(v_body) - np.linalg.norm(run.truth_velocity[-1])) < 0.1
    w_base = np.array([[m.twist.twist.angular.x, m.twist.twist.angular.y, m.twist.twist.angular.z] for m in odom])
    assert np.percentile(np.abs(w_base[:, 2]), 50) < 1.0  # rad/s; the head turns at 2.6 rad/s
    tcov = np.array(odom[-1].twist.covariance).reshape(6, 6)
    assert np.all(np.diag(tcov) > 0) and np.allclose(tcov, tcov.T) and np.all(np.linalg.eigvalsh(tcov) > -1e-15)
    assert 1e-8 < tcov[0, 0] < 1e-2 and 1e-9 < tcov[5, 5] < 1e-3

    tfs = [ts.deserialize_cdr(d, "tf2_msgs/msg/TFMessage") for _, d in tr.published["/tf"]]
    assert 0.8 * 50 * (t[-1] - t[0]) / 1e9 < len(tfs) < 1.2 * 50 * (t[-1] - t[0]) / 1e9 + 2  # 50 Hz
    last = {(x.header.frame_id, x.child_frame_id): x for x in tfs[-1].transforms}
    assert set(last) == {("map", "odom"), ("odom", "base_link"), ("base_link", "imu")}
    # base_link -> imu is the head at the encoder angle
    rot = last[("base_link", "imu")].transform.rotation
    d = so3.log(so3.quat_to_matrix(np.array([rot.x, rot.y, rot.z, rot.w])))
    stamp = last[("base_link", "imu")].header.stamp
    theta = head_angle(run.settings, np.array([(stamp.sec * 10**9 + stamp.nanosec - run.settings.start_ns) / 1e9]))[0]
    assert abs(np.arctan2(np.sin(d[2] - theta), np.cos(d[2] - theta))) < 1e-3 and np.linalg.norm(d[:2]) < 1e-9
    # map -> odom -> base_link composes to the Odometry's pose at that stamp
    def tr_of(x):  # noqa: ANN001, ANN202
        r, v = x.transform.rotation, x.transform.translation
        return np.array([v.x, v.y, v.z]), so3.quat_to_matrix(np.array([r.x, r.y, r.z, r.w]))

    (p_mo, R_mo), (p_ob, R_ob) = tr_of(last[("map", "odom")]), tr_of(last[("odom", "base_link")])
    k = int(np.flatnonzero(t == stamp.sec * 10**9 + stamp.nanosec)[0])
    assert np.allclose(p_mo + R_mo @ p_ob, p[k], atol=1e-6) and np.allclose(R_mo @ R_ob, R_base[k], atol=1e-9)
    # odom is continuous: no step in odom -> base_link beyond the motion in one tf period
    p_odom = np.array([tr_of({(x.header.frame_id, x.child_frame_id): x for x in m.transforms}[("odom", "base_link")])[0]
                       for m in tfs])
    steps = np.linalg.norm(np.diff(p_odom, axis=0), axis=1)
    assert steps.max() < 1.5 * 0.02 * np.linalg.norm(run.truth_velocity, axis=1).max() + 1e-3
    static = [ts.deserialize_cdr(d, "tf2_msgs/msg/TFMessage") for _, d in tr.published["/tf_static"]]
    assert {(x.header.frame_id, x.child_frame_id) for x in static[0].transforms} == {("imu", "scanner"), ("imu", "gnss")}
    assert tr.qos["/tf_static"].durability == "transient_local"
    g = {x.child_frame_id: x for x in static[-1].transforms}["gnss"].transform.translation
    assert np.allclose([g.x, g.y, g.z], node.engine.l_imu_gnss, atol=1.5e-3)  # republished as estimated
    datum = [ts.deserialize_cdr(d, "sensor_msgs/msg/NavSatFix") for _, d in tr.published["/kls/datum"]]
    assert len(datum) == 1 and np.allclose([datum[0].latitude, datum[0].longitude, datum[0].altitude],
                                           node.engine.origin_lla)
    fixes = [ts.deserialize_cdr(d, "sensor_msgs/msg/NavSatFix") for _, d in tr.published["/kls/fix"]]
    assert len(fixes) > 100 and fixes[-1].position_covariance_type == 3
    enu = node.engine.frame.lla_to_enu(np.array([[fixes[-1].latitude, fixes[-1].longitude, fixes[-1].altitude]]))[0]
    assert np.allclose(enu, p[-1] if fixes[-1].header.stamp == odom[-1].header.stamp else enu, atol=1e-3)

    paths = [ts.deserialize_cdr(d, "nav_msgs/msg/Path") for _, d in tr.published["/kls/path"]]
    assert paths and 0 < len(paths[-1].poses) <= run.config.live.path.max_poses
    diags = [ts.deserialize_cdr(d, "diagnostic_msgs/msg/DiagnosticArray") for _, d in tr.published["/diagnostics"]]
    assert len(diags) >= 10
    status = {s.name: s for s in diags[-1].status}
    smoother = status["kls_fusion: smoother"]
    values = {kv.key: kv.value for kv in smoother.values}
    assert smoother.level == 0 and values["state"] == "tracking"
    assert float(values["rate /imu/data Hz"]) > 350 and "NavSatFix status 2" in smoother.message
    assert int(values["factor_slots"]) > 0 and float(values["imu_ms_p99"]) > 0
    assert node.published == len(odom)


def test_fusion_node_survives_bad_messages() -> None:
    tr = MemoryTransport()
    node = FusionNode(tr, _run().config)
    pub = tr.create_publisher("/imu/data", "sensor_msgs/msg/Imu")
    pub.publish_raw(b"\x00\x01\x00\x00\x01")  # truncated
    gps = tr.create_publisher("/gnss/fix", "sensor_msgs/msg/NavSatFix")
    fix = gnss_to_msgs(_run().gnss.select(slice(0, 1)))[0]
    fix.status.status = 0
    fix.latitude = float("nan")
    gps.publish(fix)
    tr.spin_once()
    diag = node.diagnostics()
    assert diag[0].level >= 1 and "NavSatFix" in diag[0].message


def test_diagnostics_levels_follow_their_meaning() -> None:
    """REP-107 by meaning: STALE before any IMU message; waiting for the first fix is OK,
    not ERROR; an IMU that stops is ERROR; GNSS stamps that disagree with the IMU's (an IMU
    clock jump) are ERROR, with the reason and the reset in the message."""
    run = _run()
    tr = MemoryTransport()
    node = FusionNode(tr, run.config)
    diag = {d.name: d for d in node.diagnostics()}
    assert diag["kls_fusion: inputs"].level == 3 and "no IMU message received yet" in diag["kls_fusion: inputs"].message
    ts = jazzy_typestore()
    pub = tr.create_publisher("/imu/data", "sensor_msgs/msg/Imu")
    for t, m in zip(run.imu.t_ns[:400].tolist(), imu_to_msgs(run.imu.select(slice(0, 400)))):
        tr.set_time_ns(t)
        pub.publish_raw(ts.serialize_cdr(m, "sensor_msgs/msg/Imu"))
        tr.spin_once()
    diag = {d.name: d for d in node.diagnostics()}
    smoother = diag["kls_fusion: smoother"]
    assert smoother.level == 0 and "waiting for the first GNSS fix on /gnss/fix" in smoother.message
    assert diag["kls_fusion: inputs"].level == 0
    tr.set_time_ns(int(run.imu.t_ns[400]) + 2 * 10**9)
    assert {d.name: d for d in node.diagnostics()}["kls_fusion: inputs"].level == 2  # the IMU stopped

    # IMU header stamps 2 s back at 6 s: reset, then the GNSS stamps run ahead of the IMU's
    run = _run()
    tr = MemoryTransport()
    node = FusionNode(tr, run.config)
    stamps = run.imu.t_ns.copy()
    stamps[stamps >= run.settings.start_ns + 6 * 10**9] -= 2 * 10**9
    from kls_fusion.types import ImuSamples

    jumped = ImuSamples(stamps, run.imu.gyro, run.imu.accel)
    events = [(t, 0, "/imu/data", ts.serialize_cdr(m, "sensor_msgs/msg/Imu"))
              for t, m in zip(run.imu.t_ns.tolist(), imu_to_msgs(jumped))]
    events += [(t + 60_000_000, 2, "/gnss/fix", ts.serialize_cdr(m, "sensor_msgs/msg/NavSatFix"))
               for t, m in zip(run.gnss.t_ns.tolist(), gnss_to_msgs(run.gnss))]
    events += [(t, 1, "/scanner/frame_angle", ts.serialize_cdr(m, "sensor_msgs/msg/JointState"))
               for t, m in zip(run.frame_angles.t_ns.tolist(), frame_angles_to_msgs(run.frame_angles))]
    events.sort(key=lambda e: (e[0], e[1]))
    pubs = {topic: tr.create_publisher(topic, msgtype) for topic, msgtype in (
        ("/imu/data", "sensor_msgs/msg/Imu"), ("/gnss/fix", "sensor_msgs/msg/NavSatFix"),
        ("/scanner/frame_angle", "sensor_msgs/msg/JointState"))}
    for t, _, topic, raw in events:
        tr.set_time_ns(t)
        pubs[topic].publish_raw(raw)
        tr.spin_once()
    smoother = {d.name: d for d in node.diagnostics()}["kls_fusion: smoother"]
    assert smoother.level == 2 and "ahead of the IMU's" in smoother.message and "since the reset" in smoother.message
    values = {k: v for k, v in smoother.values.items()}
    assert values["time_jump_resets"] == 1
    # every odometry message published is right (none after the reset)
    odom = [ts.deserialize_cdr(d, "nav_msgs/msg/Odometry") for _, d in tr.published["/kls/odometry"]]
    t = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in odom], dtype=np.int64)
    p = np.array([[m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z] for m in odom])
    q = np.array([[m.pose.pose.orientation.x, m.pose.pose.orientation.y, m.pose.pose.orientation.z,
                   m.pose.pose.orientation.w] for m in odom])
    err, _ = pose_errors(PoseSamples(t_ns=t, p=p, q=q), run.truth)
    assert len(err) > 500 and err.max() < 0.1
