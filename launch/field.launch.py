"""Field launch: the fusion node and the recorder, both configured from one parameter YAML.

    ros2 launch kls_fusion field.launch.py config:=/path/to/device.yaml [record:=false]

The YAML is the project's ``kls_fusion: ros__parameters: {...}`` file; it is validated and
flattened once here (kls_fusion.nodes.params.ros_parameters) and handed to both nodes, so
the recorder (node name kls_recorder) gets the same values as the fusion node (kls_fusion).
"""
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription


def _nodes(context, *args, **kwargs):
    from kls_fusion.nodes.params import ros_parameters

    params = ros_parameters(LaunchConfiguration("config").perform(context) or None)
    return [
        Node(package="kls_fusion", executable="fusion_node", name="kls_fusion", output="screen",
             parameters=[params]),
        Node(package="kls_fusion", executable="recorder_node", name="kls_recorder", output="screen",
             parameters=[params], condition=IfCondition(LaunchConfiguration("record"))),
    ]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="", description="kls_fusion parameter YAML"),
        DeclareLaunchArgument("record", default_value="true", description="start the recorder too"),
        OpaqueFunction(function=_nodes),
    ])
