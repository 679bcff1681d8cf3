"""The nodes, written against kls_fusion.transport: fusion_node (live smoother outputs) and
recorder_node (raw rosbag2 MCAP recording); params: the parameter YAML for the launch file."""
