"""Simulator of kinematic laser scanning datasets with exact truth.

Modules: ``scene`` (residential block meshes with labels, exact ray casting),
``platforms`` (car / bike / walker base trajectories as quintic splines),
``trajectory`` (rotating head: exact imu-frame kinematics and error-free IMU readings),
``sensors`` (IMU, GNSS and line-scanner models), ``dataset`` (``SimSettings``,
``simulate(settings, out_dir) -> SimResult``: bag + config + truth, written in chunks).
Nothing here imports ROS; the bag is written with rosbags through ``kls_fusion.io.bags``.
"""
