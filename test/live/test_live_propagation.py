"""The IMU-rate output alone: extended sample by sample it equals the propagation rebuilt from
the keyframe over the same samples, and it follows a known motion."""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.live.imu_buffer import ImuBuffer, ImuNoise, combined_params
from kls_fusion.live.propagation import OutputPropagator
from kls_fusion.live.smoother import Keyframe

NS = 1_000_000_000


def test_stepwise_output_equals_the_rebuilt_one_and_the_truth() -> None:
    """Head turning at 150 deg/s, constant specific force in map, no gravity: 1 s of steps from
    a keyframe at 0.5 s; the pose equals a rebuild over the same samples (to rounding) and the
    truth (0.1 mm, 1e-6 rad)."""
    import gtsam

    rate, f_map = np.radians(150.0), np.array([0.5, -0.3, 0.2])
    ts = np.arange(0.0, 2.0, 1.0 / 400.0)
    gyro = np.array([0.0, 0.0, rate])
    accel = [so3.exp(np.array([0.0, 0.0, rate * t])).T @ f_map for t in ts]
    buf = ImuBuffer()
    prm = combined_params(gtsam, np.zeros(3), ImuNoise(*(np.eye(3) * 1e-6,) * 4))
    t_kf = 0.5
    R_kf = so3.exp(np.array([0.0, 0.0, rate * t_kf]))
    p_kf, v_kf = 0.5 * f_map * t_kf**2, f_map * t_kf
    pose = gtsam.Pose3(gtsam.Rot3(R_kf), p_kf)
    kf = Keyframe(0, int(t_kf * NS), pose, v_kf, gtsam.imuBias.ConstantBias(), np.eye(6) * 1e-6, np.eye(3) * 1e-4,
                  nav=gtsam.NavState(pose, v_kf), R=R_kf)
    out = OutputPropagator(gtsam, buf)
    k_kf = int(round(t_kf * 400))
    for k in range(k_kf + 1):
        buf.append(int(round(ts[k] * NS)), gyro, accel[k])
    out.rebuild(kf, prm, 0.0, "tracking")
    for k in range(k_kf + 1, k_kf + 401):
        t_ns = int(round(ts[k] * NS))
        buf.append(t_ns, gyro, accel[k])
        stepped = out.step(t_ns, gyro, accel[k], "tracking")
    again = OutputPropagator(gtsam, buf).rebuild(kf, prm, 0.0, "tracking")
    assert stepped.t_ns == again.t_ns == int(round(ts[k_kf + 400] * NS))
    assert np.allclose(stepped.p, again.p, atol=1e-12) and np.allclose(stepped.q, again.q, atol=1e-12)
    t = ts[k_kf + 400]
    assert np.linalg.norm(stepped.p - 0.5 * f_map * t**2) < 1e-4
    assert np.linalg.norm(stepped.v - f_map * t) < 1e-4
    R_true = so3.exp(np.array([0.0, 0.0, rate * t]))
    assert np.linalg.norm(so3.log(R_true.T @ stepped.R_map_imu)) < 1e-6
    assert np.allclose(stepped.omega, gyro) and stepped.state == "tracking"
    cov = stepped.cov  # ROS order, grows from the keyframe's
    assert cov.shape == (6, 6) and np.all(np.diag(cov)[0:3] > 1e-6)
