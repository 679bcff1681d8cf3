"""Field launch: the fusion node and the recorder, both configured from one parameter YAML.

    ros2 launch kls_fusion field.launch.py config:=/path/to/device.yaml [record:=false]
        [namespace:=field] [use_sim_time:=true] [log_level:=debug]

The YAML is a ROS 2 params file (``kls_fusion:``, ``/**:`` or ``/<ns>/<node>:`` entries with
``ros__parameters``); it is validated and flattened once here
(kls_fusion.io.node_params.ros_parameters) and handed to both nodes, so the recorder (node
name kls_recorder) gets the same values as the fusion node (kls_fusion).  ROS-reserved keys
of the file (``use_sim_time``, ``qos_overrides.*``) pass through; the ``use_sim_time``
argument overrides the file's.  Both nodes run in ``namespace``: their relative output
topics (``kls/odometry`` ...) and services (``~/reset``, ``~/set_datum``) move with it.
"""
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def _nodes(context, *args, **kwargs):
    from kls_fusion.io.node_params import ros_parameters

    params = ros_parameters(LaunchConfiguration("config").perform(context) or None)
    sim = LaunchConfiguration("use_sim_time").perform(context).strip().lower()
    if sim in ("true", "false"):
        params["use_sim_time"] = sim == "true"
    ns = LaunchConfiguration("namespace").perform(context)
    log = ["--ros-args", "--log-level", LaunchConfiguration("log_level").perform(context)]
    return [
        Node(package="kls_fusion", executable="fusion_node", name="kls_fusion", namespace=ns, output="screen",
             parameters=[params], arguments=log),
        Node(package="kls_fusion", executable="recorder_node", name="kls_recorder", namespace=ns, output="screen",
             parameters=[params], arguments=log, condition=IfCondition(LaunchConfiguration("record"))),
    ]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="", description="kls_fusion parameter YAML (ROS 2 params file)"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder too"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of both nodes"),
        DeclareLaunchArgument("use_sim_time", default_value="", description="true/false; empty = the file's value"),
        DeclareLaunchArgument("log_level", default_value="info", description="debug, info, warn, error"),
        OpaqueFunction(function=_nodes),
    ])
