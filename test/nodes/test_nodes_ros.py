"""ROS citizenship without ROS: params files (/**, node names, reserved keys), descriptors,
services (~/reset, ~/set_datum), the node clock jumping back, frame options, name resolution."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.config import Config, load_config, replace
from kls_fusion.errors import ConfigError
from kls_fusion.geometry.head import rz
from kls_fusion.io import ros_frames as F
from kls_fusion.io.node_params import parameter_docs
from kls_fusion.io.ros_params import matches, node_parameters
from kls_fusion.nodes.fusion_node import FusionNode
from kls_fusion.transport.base import resolve_name
from kls_fusion.transport.memory_transport import MemoryTransport
from kls_fusion.transport.services import SET_DATUM, TRIGGER, default_message

PARAMS = """
/**:
  ros__parameters:
    use_sim_time: true
    qos_overrides:
      /imu/data:
        subscription:
          depth: 2000
    live:
      lag_s: 4.0
/field/kls_fusion:
  ros__parameters:
    live.gnss.outage_s: 2.0
    ros:
      odom_frame: ""
ekf_node:
  ros__parameters:
    frequency: 30.0
"""


@pytest.mark.filterwarnings("ignore:.*config has no")
def test_params_file_wildcards_node_names_and_reserved_keys(tmp_path: Path) -> None:
    path = tmp_path / "p.yaml"
    path.write_text(PARAMS)
    cfg = load_config(path)  # the CLI: every entry for kls_fusion / kls_recorder / wildcards
    assert cfg.live.lag_s == 4.0 and cfg.live.gnss.outage_s == 2.0 and cfg.ros.odom_frame == ""
    import yaml

    data = yaml.safe_load(PARAMS)
    own, ros = node_parameters(data, "/field/kls_fusion")
    assert own == {"live": {"lag_s": 4.0, "gnss": {"outage_s": 2.0}}, "ros": {"odom_frame": ""}}
    assert ros == {"use_sim_time": True, "qos_overrides./imu/data.subscription.depth": 2000}
    own, _ = node_parameters(data, "/other/kls_fusion")  # only /** applies
    assert own == {"live": {"lag_s": 4.0}}
    assert matches("/**/kls_fusion", "/kls_fusion") and matches("/**", "/a/b") and not matches("/a/*", "/b/x")
    assert matches("kls_recorder", "/kls_recorder") and not matches("/kls_fusion", "/ns/kls_fusion")
    path.write_text("ekf_node:\n  ros__parameters:\n    frequency: 30.0\n")
    with pytest.raises(ConfigError, match="no entry for kls_fusion or kls_recorder"):
        load_config(path)
    path.write_text("/**:\n  ros__parameters:\n    live:\n      lagg_s: 1.0\n")
    with pytest.raises(ConfigError, match="unknown config key 'live.lagg_s'"):
        load_config(path)


def test_parameter_descriptors_have_units_ranges_and_read_only() -> None:
    docs = parameter_docs()
    assert set(docs) >= {"live.lag_s", "ros.imu_queue_depth", "ros.map_frame"}
    lag = docs["live.lag_s"]
    assert lag.unit == "s" and "[s]" in lag.description and "window" in lag.description
    assert lag.low == 0.0 and lag.read_only
    assert not docs["live.publish_rate_hz"].read_only and docs["live.publish_rate_hz"].unit == "Hz"
    assert not docs["ros.publish_tf"].read_only
    assert docs["ros.odometry_child"].choices == ("base_link", "imu")
    assert docs["imu.delay_s"].low is None  # a delay may be negative


def test_names_resolve_like_ros() -> None:
    assert resolve_name("kls/odometry", "/field") == "/field/kls/odometry"
    assert resolve_name("/tf", "/field") == "/tf"
    assert resolve_name("~/reset", "/field", "kls_fusion") == "/field/kls_fusion/reset"
    assert resolve_name("kls/odometry") == "/kls/odometry"


def test_frame_names_are_checked() -> None:
    with pytest.raises(ConfigError, match="ros.base_link_frame"):
        F.check_frames(replace(Config(), ros={"base_link_frame": "/base_link"}))
    with pytest.raises(ConfigError, match="also ros.map_frame"):
        F.check_frames(replace(Config(), ros={"odom_frame": "map"}))
    F.check_frames(replace(Config(), ros={"odom_frame": ""}))


def test_lever_covariance_and_odom_integrator_against_known_motion() -> None:
    # a point 1 m east of the imu: a yaw variance of s^2 gives it a north variance of s^2 (1 m lever)
    cov = np.diag([1e-4, 1e-4, 1e-4, 0.0, 0.0, 4e-4])
    out = F.lever_pose_cov(cov, np.array([1.0, 0.0, 0.0]))
    assert np.isclose(out[1, 1], 1e-4 + 4e-4) and np.isclose(out[0, 0], 1e-4) and np.isclose(out[1, 5], 4e-4)
    # a base driving a circle (radius 10 m at 1 m/s) with the head spinning at 2.6 rad/s: the integrated odom
    # pose follows the true one (only the head's angle and the gyro enter the rotation)
    odo = F.OdomIntegrator()
    w_yaw, r, head = 0.1, 10.0, 2.6
    for k in range(0, 4001):
        t = k * 0.0025
        yaw = w_yaw * t
        R_mb = rz(yaw)
        p = np.array([r * np.sin(yaw), r * (1 - np.cos(yaw)), 0.0])
        R_bi = rz(head * t)
        s = F.ChildState(int(round(t * 1e9)), p, R_mb, np.array([r * w_yaw, 0.0, 0.0]), np.array([0, 0, w_yaw]),
                         np.eye(6), np.eye(6))
        omega_imu = np.array([0.0, 0.0, w_yaw + head])  # imu rate in imu axes (about the common z axis)
        po, Ro = odo.step(s, R_bi, omega_imu)
    assert np.allclose(po, p, atol=2e-4) and np.allclose(Ro, R_mb, atol=1e-6)
    p_mo, R_mo = odo.map_to_odom(s)
    assert np.allclose(p_mo, 0.0, atol=2e-4) and np.allclose(R_mo, np.eye(3), atol=1e-6)


def _sim():  # noqa: ANN202
    from test_nodes_fusion import _drive, _run

    return _run(), _drive


@pytest.mark.slow
def test_services_reset_and_set_datum_and_a_replay_after_a_clock_jump() -> None:
    """A bag played twice into a running node gives Odometry both times (clock back -> reset with a
    WARN); ~/reset and ~/set_datum answer and restart the engine."""
    import logging

    run, drive = _sim()
    tr = MemoryTransport(namespace="/field")
    node = FusionNode(tr, run.config)
    records: list[str] = []
    tr.log = lambda level, text: records.append(f"{level}: {text}")  # type: ignore[method-assign]
    logging.getLogger("kls_fusion").setLevel(logging.INFO)

    def _pubs() -> int:
        return len(tr.published["/field/kls/odometry"])

    drive(tr, run)
    first = _pubs()
    assert first > 0.6 * len(run.imu)
    drive(tr, run)  # the same bag again: clock and stamps go back 14 s
    second = _pubs() - first
    assert second > 0.6 * len(run.imu), records[-10:]
    assert any(r.startswith("warn") and "jumped back" in r for r in records)
    assert node.resets["clock"] == 1

    resp = tr.call("~/reset", default_message(tr.ts, TRIGGER + "_Request"))
    assert resp.success and "was tracking" in resp.message and node.engine.state == "waiting"
    assert "/field/kls_fusion/reset" in tr.services and "/field/kls_fusion/set_datum" in tr.services
    req = default_message(tr.ts, SET_DATUM + "_Request")
    req.geo_pose.position.latitude, req.geo_pose.position.longitude, req.geo_pose.position.altitude = 48.2, 11.5, 500.0
    req.geo_pose.orientation.w = 1.0
    tr.call("~/set_datum", req)
    assert np.allclose(node.engine.origin_lla, [48.2, 11.5, 500.0])
    datum = [tr.ts.deserialize_cdr(d, "sensor_msgs/msg/NavSatFix") for _, d in tr.published["/field/kls/datum"]]
    assert [round(d.latitude, 6) for d in datum][-1] == 48.2
    assert any("datum set to" in r for r in records) and any(r.startswith("info: kls_fusion: aligned") for r in records)


@pytest.mark.slow
def test_tf_off_no_odom_frame_and_imu_child() -> None:
    run, drive = _sim()
    cfg = replace(run.config, ros={"publish_tf": False, "odometry_child": "imu"})
    tr = MemoryTransport()
    FusionNode(tr, cfg)
    drive(tr, run)
    assert not tr.published.get("/tf")
    odom = tr.ts.deserialize_cdr(tr.published["/kls/odometry"][-1][1], "nav_msgs/msg/Odometry")
    assert odom.child_frame_id == "imu"
    cfg = replace(run.config, ros={"odom_frame": ""})
    tr = MemoryTransport()
    FusionNode(tr, cfg)
    drive(tr, run)
    last = tr.ts.deserialize_cdr(tr.published["/tf"][-1][1], "tf2_msgs/msg/TFMessage")
    assert {(x.header.frame_id, x.child_frame_id) for x in last.transforms} == {("map", "base_link"),
                                                                                ("base_link", "imu")}


@pytest.mark.filterwarnings("ignore:.*config has no")
def test_launch_parameters_pass_reserved_keys_and_declare_the_arguments(tmp_path: Path) -> None:
    from kls_fusion.io.node_params import ros_parameters

    path = tmp_path / "p.yaml"
    path.write_text(PARAMS)
    flat = ros_parameters(path)
    assert flat["use_sim_time"] is True and flat["qos_overrides./imu/data.subscription.depth"] == 2000
    assert flat["live.lag_s"] == 4.0 and flat["ros.odom_frame"] == ""
    src = (Path(__file__).resolve().parents[2] / "launch" / "field.launch.py").read_text()
    for arg in ("config", "record", "namespace", "use_sim_time", "log_level"):
        assert f'DeclareLaunchArgument("{arg}"' in src
    assert "namespace=ns" in src and '"--log-level"' in src


def test_trajectory_bag_messages_carry_the_frames_and_covariances() -> None:
    from kls_fusion.geometry import so3

    run, _ = _sim()
    truth = run.truth.select(slice(0, 2000, 50))
    n = len(truth)
    vel = np.asarray(run.truth_velocity)[0:2000:50]
    sigma = np.tile([0.01, 0.02, 0.03, 0.001, 0.001, 0.002, 0.01, 0.02, 0.05], (n, 1))
    msgs = list(F.trajectory_bag_messages(run.config, truth, vel, np.zeros((n, 3)), frame_angles=run.frame_angles,
                                          sigma=sigma, l_gnss=[0.1, 0.0, 0.3]))
    assert msgs[0][0] == "/tf_static"
    assert {(x.header.frame_id, x.child_frame_id) for x in msgs[0][2].transforms} == {("imu", "scanner"),
                                                                                      ("imu", "gnss")}
    odom = [m for topic, _, m in msgs if topic == "/kls/odometry"]
    tfs = [m for topic, _, m in msgs if topic == "/tf"]
    assert len(odom) == len(tfs) == n and odom[0].child_frame_id == "base_link"
    cov = np.array(odom[5].pose.covariance).reshape(6, 6)
    assert np.all(np.diag(cov)[:3] >= np.array([0.01, 0.02, 0.03]) ** 2 - 1e-12)
    assert np.isclose(cov[5, 5], np.radians(0.05) ** 2) and np.allclose(cov, cov.T)
    tcov = np.array(odom[5].twist.covariance).reshape(6, 6)
    assert np.isclose(np.trace(tcov[:3, :3]), 0.001**2 + 0.001**2 + 0.002**2, rtol=1e-3)
    # map -> odom -> base_link -> imu composes to the truth imu pose
    T = {(x.header.frame_id, x.child_frame_id): x.transform for x in tfs[5].transforms}

    def mat(tr):  # noqa: ANN001, ANN202
        r, v = tr.rotation, tr.translation
        return np.array([v.x, v.y, v.z]), so3.quat_to_matrix(np.array([r.x, r.y, r.z, r.w]))

    (p1, R1), (p2, R2), (p3, R3) = mat(T[("map", "odom")]), mat(T[("odom", "base_link")]), mat(T[("base_link", "imu")])
    R = R1 @ R2 @ R3
    p = p1 + R1 @ (p2 + R2 @ p3)
    assert np.allclose(p, truth.p[5], atol=1e-9) and np.allclose(R, so3.quat_to_matrix(truth.q[5]), atol=1e-6)


def test_play_clock_loop_topics_remap(tmp_path: Path) -> None:
    from kls_fusion.commands.play import parse_remaps, play_bag
    from kls_fusion.errors import KlsError
    from kls_fusion.sim.analytic_run import SyntheticSettings, synthesize, write_bag

    run = synthesize(SyntheticSettings(duration_s=1.0, seed=3))
    bag = tmp_path / "bag"
    write_bag(run, str(bag), points_hz=2.0, points_per_message=100)
    tr = MemoryTransport()
    counts = play_bag(bag, rate=0.0, start_delay_s=0.0, transport=tr, topics=["/imu/data", "/gnss/fix"],
                      loops=2, clock_hz=1e6, remap=parse_remaps(["/imu/data:=/imu_raw"]))
    n_imu = len(run.imu)
    assert counts == {"/imu_raw": 2 * n_imu, "/gnss/fix": 2 * len(run.gnss)}
    assert "/scanner/points" not in tr.published and "/imu/data" not in tr.published
    clocks = [tr.ts.deserialize_cdr(d, "rosgraph_msgs/msg/Clock").clock for _, d in tr.published["/clock"]]
    t = np.array([c.sec * 10**9 + c.nanosec for c in clocks])
    assert len(t) > n_imu and t.min() == run.imu.t_ns.min() and np.count_nonzero(np.diff(t) < 0) == 1  # one loop back
    with pytest.raises(KlsError, match="FROM:=TO"):
        parse_remaps(["/a=/b"])
    with pytest.raises(KlsError, match="no such topic"):
        play_bag(bag, rate=0.0, start_delay_s=0.0, transport=MemoryTransport(), topics=["/nope"])


def test_qos_overrides_from_the_params_file(tmp_path: Path) -> None:
    from kls_fusion.io.node_params import qos_overrides_of
    from kls_fusion.transport.base import QosProfile, apply_qos_overrides

    path = tmp_path / "p.yaml"
    path.write_text(PARAMS.replace("depth: 2000", "depth: 2000\n          reliability: reliable"))
    over = qos_overrides_of(path)
    assert over == {"/imu/data.subscription.depth": 2000, "/imu/data.subscription.reliability": "reliable"}
    q = apply_qos_overrides(QosProfile("best_effort", 800), over, "/imu/data", "subscription")
    assert q == QosProfile("reliable", 2000)
    assert apply_qos_overrides(QosProfile("best_effort", 8), over, "/imu/data", "publisher") == QosProfile(
        "best_effort", 8)
    tr = MemoryTransport(qos_overrides=over)
    run, _ = _sim()
    FusionNode(tr, run.config)
    assert tr.qos["/imu/data"] == QosProfile("reliable", 2000)
    with pytest.raises(ConfigError, match="qos_overrides./imu/data.subscription.depth"):
        apply_qos_overrides(QosProfile(), {"/imu/data.subscription.depth": 0}, "/imu/data", "subscription")


def test_imu_decoder_refuses_other_encapsulations() -> None:
    from msg_adapters.raw import imu_from_cdr

    with pytest.raises(ValueError, match="not XCDR1"):
        imu_from_cdr(b"\x00\x07\x00\x00" + bytes(320))


def test_refused_samples_warn_in_the_diagnostics() -> None:
    run, _ = _sim()
    tr = MemoryTransport()
    node = FusionNode(tr, run.config)
    tr.refused = {"/imu/data": 3}  # type: ignore[attr-defined]
    tr.set_time_ns(10**9)
    node._imu_total = 1
    node._counts["/imu/data"] = 400
    inputs = {d.name: d for d in node.diagnostics()}["kls_fusion: inputs"]
    assert inputs.level == 1 and "/imu/data 3" in inputs.message and inputs.values["refused /imu/data"] == 3
