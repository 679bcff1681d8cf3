"""ROS message <-> numpy conversions that work on rclpy and rosbags message classes alike.

Readers take lists of messages (any class with the ROS attribute layout) and return the
typed containers of :mod:`kls_fusion.types` (the data contract, the one module of the core
this package depends on); builders take ``types=`` (default: rosbags Jazzy classes,
:func:`rclpy_types` under rclpy).  :mod:`msg_adapters.raw` reads serialized messages
directly (fast path for bags).
"""
from msg_adapters.builders import (
    Diagnostic,
    diagnostic_array,
    odometry_msg,
    odometry_msgs,
    path_msg,
    pose_stamped_msg,
    tf_message,
    transform_stamped_msg,
)
from msg_adapters.imu import imu_from_msgs, imu_to_msgs
from msg_adapters.joint_state import frame_angles_from_msgs, frame_angles_to_msgs
from msg_adapters.navsatfix import gnss_from_msgs, gnss_to_msgs
from msg_adapters.pointcloud2 import DecodedCloud, cloud_msg, decode_cloud, scan_from_msg, scan_to_msg
from msg_adapters.poses import (
    diagnostics_from_msg,
    poses_from_odometry,
    poses_from_path,
    poses_from_pose_stamped,
    poses_from_tf,
)
from msg_adapters.typesys import jazzy_types, jazzy_typestore, rclpy_types

__all__ = [
    "DecodedCloud",
    "Diagnostic",
    "cloud_msg",
    "decode_cloud",
    "diagnostic_array",
    "diagnostics_from_msg",
    "frame_angles_from_msgs",
    "frame_angles_to_msgs",
    "gnss_from_msgs",
    "gnss_to_msgs",
    "imu_from_msgs",
    "imu_to_msgs",
    "jazzy_types",
    "jazzy_typestore",
    "odometry_msg",
    "odometry_msgs",
    "path_msg",
    "pose_stamped_msg",
    "poses_from_odometry",
    "poses_from_path",
    "poses_from_pose_stamped",
    "poses_from_tf",
    "rclpy_types",
    "scan_from_msg",
    "scan_to_msg",
    "tf_message",
    "transform_stamped_msg",
]
