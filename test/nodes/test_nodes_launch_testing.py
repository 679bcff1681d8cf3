"""launch_testing of field.launch.py: both nodes start and publish /diagnostics (ROS 2 only)."""
from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

launch_testing = pytest.importorskip(
    "launch_testing", reason="launch_testing (ROS 2) is not installed: the field launch file is not started here")


@pytest.mark.launch_test
def generate_test_description():  # pragma: no cover - runs only under ROS 2 with launch_testing
    import launch.actions
    from launch.launch_description_sources import PythonLaunchDescriptionSource

    import launch

    return launch.LaunchDescription([
        launch.actions.IncludeLaunchDescription(PythonLaunchDescriptionSource(str(ROOT / "launch" / "field.launch.py")),
                                                launch_arguments={"record": "false"}.items()),
        launch_testing.actions.ReadyToTest(),
    ])


class TestNodesUp:  # pragma: no cover - runs only under ROS 2 with launch_testing
    def test_diagnostics_arrive(self, proc_output) -> None:  # type: ignore[no-untyped-def]
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        rclpy.init()
        node = rclpy.create_node("kls_launch_probe")
        got = []
        node.create_subscription(DiagnosticArray, "/diagnostics", got.append, 10)
        try:
            for _ in range(100):
                rclpy.spin_once(node, timeout_sec=0.1)
                if got:
                    break
            assert got, "no /diagnostics from the launched nodes"
        finally:
            node.destroy_node()
            rclpy.shutdown()
