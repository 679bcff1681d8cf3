"""The ROS side: parameters for the launch file (always), rclpy and launch_testing (skipped,
with the reason, where ROS 2 is not installed)."""
from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

from kls_fusion.config import Config, config_from_dict, dump_config, replace
from kls_fusion.io.node_params import ros_parameters

ROOT = Path(__file__).resolve().parents[2]


def _unflatten(flat: dict) -> dict:
    out: dict = {}
    for key, value in flat.items():
        section, name = key.split(".", 1)
        out.setdefault(section, {})[name] = value
    return out


def test_ros_parameters_flatten_the_config_and_round_trip(tmp_path: Path) -> None:
    cfg = replace(Config(), live={"lag_s": 3.0}, frame={"origin_lla": [48.1, 11.6, 520.0]})
    path = tmp_path / "c.yaml"
    dump_config(cfg, path)
    flat = ros_parameters(path)
    assert flat["live.lag_s"] == 3.0 and flat["frame.origin_lla"] == [48.1, 11.6, 520.0]
    assert "recorder.topics" not in flat  # empty list: no type for an override, declared typed by the node
    assert config_from_dict(_unflatten(flat)) == cfg
    assert ros_parameters(None)["topics.imu"] == "/imu/data"


def test_launch_file_declares_both_nodes_with_a_config_argument() -> None:
    tree = ast.parse((ROOT / "launch" / "field.launch.py").read_text())
    src = ast.unparse(tree)
    assert "generate_launch_description" in src and "DeclareLaunchArgument('config'" in src
    assert "executable='fusion_node'" in src and "executable='recorder_node'" in src
    setup = (ROOT / "setup.py").read_text()
    assert "fusion_node = kls_fusion.nodes.fusion_node:main" in setup
    assert "recorder_node = kls_fusion.nodes.recorder_node:main" in setup


@pytest.mark.skipif(importlib.util.find_spec("rclpy") is None, reason="rclpy (ROS 2 Jazzy) is not installed")
def test_fusion_node_over_rclpy_declares_typed_parameters() -> None:
    import rclpy

    from kls_fusion.nodes.fusion_node import FusionNode
    from kls_fusion.transport.rclpy_transport import RclpyTransport

    tr = RclpyTransport("kls_fusion", args=["--ros-args", "-p", "live.lag_s:=4.0"])
    try:
        cfg = tr.config(Config())
        assert cfg.live.lag_s == 4.0
        assert tr.node.get_parameter("frame.origin_lla").type_ is not None
        (lag,) = tr.node.describe_parameters(["live.lag_s"])
        assert lag.read_only and "[s]" in lag.description and lag.floating_point_range
        node = FusionNode(tr, cfg)
        tr.spin_once(0.1)
        names = {n for n, _ in tr.node.get_service_names_and_types()}
        assert "/kls_fusion/reset" in names
        from rclpy.parameter import Parameter

        tr.node.set_parameters([Parameter("ros.publish_tf", value=False)])
        assert node._publish_tf is False  # a runtime key, applied by the on-set callback
    finally:
        tr.shutdown()
        rclpy.try_shutdown()
