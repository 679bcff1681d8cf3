"""Simulator of kinematic laser scanning datasets with exact truth.

Modules: ``scene`` (residential block meshes with labels, exact ray casting),
``platforms`` (car / bike / walker base trajectories as quintic splines),
``trajectory`` (rotating head: exact imu-frame kinematics and error-free IMU readings),
``sensors`` (IMU, GNSS and line-scanner models), ``dataset`` (``SimSettings``,
``simulate(settings, out_dir) -> SimResult``: bag + config + truth, written in chunks).
Compact analytic runs with exact truth for the tests and benches: ``analytic_run``
(navigation sensors of a car with the rotating head, for the live engine), ``gnss_imu_truth``
(the GNSS/IMU and joint adjustments), ``kalman_synth`` (the Kalman filter, alignment and
strapdown), ``lidar_synth`` (a small street and a line scanner for the LiDAR feature tests, no IMU),
``rotation_synth`` (gyro + encoder of the turning head for the rotation calibration);
the simulator and the three runs with an IMU take its error-free readings from
:func:`kls_fusion.geometry.earth.ideal_imu`.
Nothing here imports ROS; the bag is written with rosbags through ``kls_fusion.io.bags``.
"""
