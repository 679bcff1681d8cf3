"""The live (on-vehicle) sliding-window smoother on GTSAM, fed with plain containers, no ROS.

engine: :class:`~kls_fusion.live.engine.LiveEngine`; alignment: closed-form initial
attitude from any heading; imu_timing: IMU delay from the head's reversals; factors:
custom GTSAM factors (gyro-z scale, joint marginal prior); covariance: GTSAM <-> ROS pose
covariance; gnss: fix classification; feed: run/time the engine over containers;
synthetic: a fast, exactly consistent synthetic run for tests and benchmarks.
"""
