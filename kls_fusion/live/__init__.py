"""The live (on-vehicle) sliding-window smoother on GTSAM, fed with plain containers, no ROS.

engine: :class:`~kls_fusion.live.engine.LiveEngine`, the coordinator of the parts below
(their model: docs/live_engine.md).  Parts: imu_buffer (raw IMU samples, trapezoid
integration into GTSAM preintegration); head_angle (the encoder's head angle track, base_link
from the imu); gnss (fix classification, the reorder buffer and keyframe schedule, the
innovation gate); alignment_window (the initial alignment window) over alignment (the
closed-form fit from any heading); smoother (the GTSAM fixed-lag smoother session, restarts,
marginals); propagation (the IMU-rate output between keyframes); vehicle_constraint (the
non-holonomic constraint); stamp_watch (time jumps, gaps, clock events); imu_timing (the IMU
delay from the head's reversals); counters (event counts, keyframe records); keyframe_step
(one smoother step at a keyframe, the start, a new IMU delay); input_checks (input out of line);
reports (why not aligned, the health summary); states (the state names and codes).  Helpers:
factors (custom GTSAM factors: gyro-z scale, joint marginal prior, velocity constraint);
covariance (GTSAM <-> ROS pose covariance); feed (run and time the engine over containers).
"""
