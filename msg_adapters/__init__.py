"""ROS message <-> numpy conversions that work on rclpy and rosbags message classes alike."""
from msg_adapters.containers import FrameAngles, GnssFixes, ImuSamples, PoseSamples, Scan

__all__ = ["FrameAngles", "GnssFixes", "ImuSamples", "PoseSamples", "Scan"]
