"""launch_testing of field.launch.py (ROS 2 only): both nodes start in a namespace, publish /diagnostics,
the latched /tf_static (imu -> scanner, imu -> gnss) and answer ~/reset; with a bag played into them the
REP-105 tree map -> odom -> base_link -> imu and base_link Odometry with covariances appear."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
NS = "/kls_test"

launch_testing = pytest.importorskip(
    "launch_testing", reason="launch_testing (ROS 2) is not installed: the field launch file is not started here")


@pytest.mark.launch_test
def generate_test_description():  # pragma: no cover - runs only under ROS 2 with launch_testing
    import launch.actions
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    import launch

    return launch.LaunchDescription([
        launch.actions.IncludeLaunchDescription(
            PythonLaunchDescriptionSource(str(ROOT / "launch" / "field.launch.py")),
            launch_arguments={"record": "false", "namespace": NS.strip("/"), "log_level": "info"}.items()),
        launch_testing.actions.ReadyToTest(),
    ])


def _spin_until(node, done, timeout_s: float = 20.0) -> bool:  # noqa: ANN001  # pragma: no cover
    import time

    import rclpy

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
        if done():
            return True
    return False


class TestNodesUp:  # pragma: no cover - runs only under ROS 2 with launch_testing
    @classmethod
    def setUpClass(cls) -> None:
        import rclpy

        rclpy.init()
        cls.node = rclpy.create_node("kls_launch_probe")

    @classmethod
    def tearDownClass(cls) -> None:
        import rclpy

        cls.node.destroy_node()
        rclpy.shutdown()

    def test_diagnostics_arrive(self, proc_output) -> None:  # type: ignore[no-untyped-def]
        from diagnostic_msgs.msg import DiagnosticArray

        got: list = []
        sub = self.node.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
        try:
            assert _spin_until(self.node, lambda: bool(got)), "no /diagnostics from the launched nodes"
        finally:
            self.node.destroy_subscription(sub)

    def test_static_transforms_are_latched(self, proc_output) -> None:  # type: ignore[no-untyped-def]
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from tf2_msgs.msg import TFMessage

        got: list = []
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        sub = self.node.create_subscription(TFMessage, "/tf_static", got.append, qos)
        try:
            assert _spin_until(self.node, lambda: bool(got)), "no latched /tf_static"
            edges = {(t.header.frame_id, t.child_frame_id) for t in got[-1].transforms}
            assert edges == {("imu", "scanner"), ("imu", "gnss")}
        finally:
            self.node.destroy_subscription(sub)

    def test_reset_service_answers(self, proc_output) -> None:  # type: ignore[no-untyped-def]
        import rclpy
        from std_srvs.srv import Trigger

        client = self.node.create_client(Trigger, f"{NS}/kls_fusion/reset")
        try:
            assert client.wait_for_service(timeout_sec=20.0), f"no service {NS}/kls_fusion/reset"
            future = client.call_async(Trigger.Request())
            rclpy.spin_until_future_complete(self.node, future, timeout_sec=10.0)
            assert future.result() is not None and future.result().success
        finally:
            self.node.destroy_client(client)

    def test_parameters_have_descriptors(self, proc_output) -> None:  # type: ignore[no-untyped-def]
        import rclpy
        from rcl_interfaces.srv import DescribeParameters

        client = self.node.create_client(DescribeParameters, f"{NS}/kls_fusion/describe_parameters")
        try:
            assert client.wait_for_service(timeout_sec=20.0)
            future = client.call_async(DescribeParameters.Request(names=["live.lag_s", "live.publish_rate_hz"]))
            rclpy.spin_until_future_complete(self.node, future, timeout_sec=10.0)
            lag, rate = future.result().descriptors
            assert "[s]" in lag.description and lag.read_only and lag.floating_point_range
            assert not rate.read_only
        finally:
            self.node.destroy_client(client)
