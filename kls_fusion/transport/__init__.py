"""Publish/subscribe for the nodes: base (the interface), rclpy_transport (the only place
importing rclpy), dds_transport (cyclonedds, ROS 2 wire format), memory_transport (in-process)."""
