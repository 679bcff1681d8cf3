"""The alignment window alone: its composed IMU deltas over a known motion (the rotating
head, constant specific force in map) and their Jacobians w.r.t. the IMU errors theta
against re-integration with theta changed."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import config_from_dict
from kls_fusion.geometry import so3
from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.gnss import FIXED, GnssQueue
from kls_fusion.live.imu_buffer import ImuBuffer, ImuNoise

NS = 1_000_000_000
RATE = np.radians(150.0)
F_MAP = np.array([0.5, -0.3, 0.2])


def _window() -> tuple[AlignmentWindow, float, float]:
    import gtsam

    buf = ImuBuffer()
    for t in np.arange(0.0, 3.0, 1.0 / 400.0):
        R = so3.exp(np.array([0.0, 0.0, RATE * t]))
        buf.append(int(round(t * NS)), np.array([0.0, 0.0, RATE]), R.T @ F_MAP)
    cfg = config_from_dict({})
    prior = np.r_[[0.02] * 3, [1e-3] * 3, [1e-3]]
    win = AlignmentWindow(gtsam, cfg, buf, ImuNoise(*(np.eye(3) * 1e-6,) * 4), prior, EngineCounters())
    q = GnssQueue(reorder_ns=0)
    stamps = np.arange(0.1, 2.65, 1.0 / 7.0)  # 2.43 s: shorter than live.alignment.min_s, no fit yet
    for t in stamps:
        q.push(int(round(t * NS)), np.zeros(3), np.eye(3) * 1e-4, FIXED)
    assert win.advance(q, 3 * NS, np.array([48.1, 11.6, 520.0]), np.zeros(3)) is None
    assert len(win.epochs) == len(stamps) and not win.tried
    return win, float(stamps[0]), float(stamps[-1])


def test_window_deltas_follow_the_rotating_head() -> None:
    """Six turns' worth of rotation composed over 17 epoch intervals: rotation within 1e-6 rad,
    velocity and position deltas within 0.1 mm/s and 0.1 mm."""
    win, t0, t1 = _window()
    dR, dv, dp = win.deltas[:3]
    T = t1 - t0
    R0 = so3.exp(np.array([0.0, 0.0, RATE * t0]))
    assert np.linalg.norm(so3.log(dR.T @ so3.exp(np.array([0.0, 0.0, RATE * T])))) < 1e-6
    assert np.linalg.norm(dv - R0.T @ F_MAP * T) < 1e-4
    assert np.linalg.norm(dp - R0.T @ (0.5 * F_MAP * T**2)) < 1e-4


@pytest.mark.parametrize("j", range(7))
def test_window_jacobians_match_reintegration(j: int) -> None:
    """Column j of the composed Jacobians (accelerometer bias, gyro bias, gyro-z scale error)
    against the deltas re-integrated with theta_j changed by eps."""
    win, _, _ = _window()
    dR, dv, dp, A, V, P = (x.copy() for x in win.deltas)
    eps = 1e-3 if j < 3 else 1e-6
    theta = np.zeros(7)
    theta[j] = eps
    win.reintegrate(theta)
    dR1, dv1, dp1 = win.deltas[:3]
    scale = max(np.abs(P[:, j]).max(), 1e-3)
    assert np.allclose(so3.log(dR.T @ dR1) / eps, A[:, j], atol=2e-3 * max(np.abs(A[:, j]).max(), 1e-3))
    assert np.allclose((dv1 - dv) / eps, V[:, j], atol=2e-3 * max(np.abs(V[:, j]).max(), 1e-3))
    assert np.allclose((dp1 - dp) / eps, P[:, j], atol=2e-3 * scale)
    assert np.abs(P[:, j]).max() > 0.1 or j in (3, 4)  # the column is not trivially zero
