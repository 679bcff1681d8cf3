"""The head angle track alone: unwrapping, interpolation and extrapolation against a known
head motion, the rate, and base_link from the imu pose."""
from __future__ import annotations

import math

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.geometry.head import rz
from kls_fusion.live.head_angle import HeadAngleTrack

MS = 1_000_000
NS = 1_000_000_000


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _track(theta, t_ms: np.ndarray, **kw: object) -> HeadAngleTrack:
    tr = HeadAngleTrack(**kw)  # type: ignore[arg-type]
    for t, a in zip((t_ms * MS).tolist(), _wrap(theta(t_ms / 1e3)).tolist()):
        tr.add(int(t), a)
    return tr


def test_constant_rate_is_unwrapped_interpolated_and_extrapolated_exactly() -> None:
    """2.6 rad/s (150 deg/s) sampled at 100 Hz through many wraps: the track is the line."""
    rate, a0 = 2.618, 3.0
    theta = lambda t: a0 + rate * t
    tr = _track(theta, np.arange(0, 3000, 10))  # 3 s, 7.8 rad: several wraps
    for t_ms in (0.0, 5.0, 1234.5, 2990.0, 3030.0, 3089.0):  # inside, at the newest, up to 0.1 s ahead
        t_ns = int(t_ms * MS)
        assert tr.angle_at(t_ns) == pytest.approx(theta(t_ns / NS), abs=1e-9)
    assert tr.angle_at(3091 * MS) is None  # more than 0.1 s past the newest sample
    assert tr.angle_at(-1) is None  # before the first
    ang, r = tr.angle_rate_at(1500 * MS)  # type: ignore[misc]
    assert ang == pytest.approx(theta(1.5), abs=1e-9) and r == pytest.approx(rate, rel=1e-9)


def test_reversal_rate_is_the_central_difference() -> None:
    """A head reversing sinusoidally: the rate over +-10 ms matches the derivative to O(h^2)."""
    w, amp = 2.0 * np.pi / 15.0, 20.0
    tr = _track(lambda t: amp * np.sin(w * t), np.arange(0, 20000, 5))
    for t_s in (3.0, 7.5, 11.0):
        ang, r = tr.angle_rate_at(int(t_s * NS))  # type: ignore[misc]
        assert ang == pytest.approx(amp * math.sin(w * t_s), abs=2e-4)
        assert r == pytest.approx(amp * w * math.cos(w * t_s), abs=1e-4)


def test_old_or_repeated_stamps_are_ignored() -> None:
    tr = HeadAngleTrack()
    assert tr.add(10 * MS, 0.1) and tr.add(20 * MS, 0.2)
    assert not tr.add(20 * MS, 5.0) and not tr.add(15 * MS, 5.0)
    assert len(tr) == 2 and tr.angle_at(15 * MS) == pytest.approx(0.15)
    tr.clear()
    assert tr.angle_at(15 * MS) is None and tr.add(30 * MS, -3.0) and tr.add(40 * MS, 3.0)
    assert tr.angle_at(40 * MS) == pytest.approx(-3.0 - (2 * np.pi - 6.0))  # unwrapped across -pi


def test_only_the_newest_samples_are_searched_when_they_suffice() -> None:
    """Past 256 samples the track interpolates in the newest 256 when they cover the query:
    the same answer as over all samples."""
    theta = lambda t: 0.7 * np.sin(1.3 * t) + 0.2 * t
    tr = _track(theta, np.arange(0, 10000, 10))  # 1000 samples
    for t_ms in (9000.0, 9985.0, 3000.0):  # within the newest 256, and far before them
        a = tr.angle_at(int(t_ms * MS))
        assert a == pytest.approx(float(np.interp(t_ms, np.arange(0, 10000, 10), theta(np.arange(0, 10000, 10) / 1e3))),
                                  abs=1e-12)


def test_base_pose_undoes_the_head() -> None:
    """base_link pose (truth) -> imu pose through the head angle, offset and l_base_imu -> back."""
    offset, l_base_imu = math.radians(12.0), np.array([0.04, -0.01, 0.2])
    tr = HeadAngleTrack(offset, l_base_imu)
    tr.add(0, 0.3)
    tr.add(10 * MS, 0.35)
    R_map_base = so3.exp(np.array([0.02, -0.03, 1.2]))
    p_map_base = np.array([5.0, 6.0, 7.0])
    R_map_imu = R_map_base @ rz(np.array(0.325 + offset))  # R_base_imu = Rz(angle + offset)
    p_map_imu = p_map_base + R_map_imu @ l_base_imu
    p, R = tr.base_pose(5 * MS, p_map_imu, R_map_imu)  # type: ignore[misc]
    assert np.allclose(p, p_map_base, atol=1e-12) and np.allclose(R, R_map_base, atol=1e-12)
    assert tr.base_pose(200 * MS, p_map_imu, R_map_imu) is None


def test_base_pose_with_a_tilted_imu_and_a_reversed_encoder() -> None:
    """The live track uses the head model: a tilted imu (extrinsics.axis_tilt_deg) and an encoder
    counting the other way (encoder_sense -1) give the true base pose back."""
    from kls_fusion.config import config_from_dict
    from kls_fusion.geometry.head import head_model

    cfg = config_from_dict({"extrinsics": {"axis_tilt_deg": [0.3, -0.4], "encoder_sense": -1,
                                           "encoder_offset_deg": 0.6, "l_base_imu": [0.02, 0.0, 0.3]}})
    head = head_model(cfg.extrinsics)
    track = HeadAngleTrack(head.encoder_offset, head.l_base_imu, sense=head.encoder_sense, R_head_imu=head.R_head_imu)
    rng = np.random.default_rng(2)
    t = np.arange(0, 2_000_000_000, 10_000_000)
    theta = 0.3 + 2.6 * t * 1e-9  # head angle about the head's z
    for ti, th in zip(t, theta):
        reading = -(th - math.radians(0.6))  # encoder = (theta - offset) / sense
        track.add(int(ti), float((reading + math.pi) % (2 * math.pi) - math.pi))
    R_map_base = so3.exp(rng.normal(size=3) * 0.3)
    k = 120
    R_map_imu = R_map_base @ so3.exp(np.array([0.0, 0.0, theta[k]])) @ head.R_head_imu
    p_map_imu = np.array([1.0, 2.0, 3.0])
    p_base, R_base = track.base_pose(int(t[k]), p_map_imu, R_map_imu)
    assert np.degrees(np.linalg.norm(so3.log(R_base.T @ R_map_base))) < 1e-6
    np.testing.assert_allclose(p_base, p_map_imu - R_map_imu @ head.l_base_imu, atol=1e-12)


def test_track_rotation_is_the_head_model_s() -> None:
    from kls_fusion.geometry.head import HeadModel

    head = HeadModel(tilt=np.radians([0.3, -0.2]), encoder_offset=0.4, encoder_sense=-1, l_base_imu=np.array([0.01, 0, 0]))
    track = HeadAngleTrack(head.encoder_offset, head.l_base_imu, sense=head.encoder_sense, R_head_imu=head.R_head_imu)
    readings = np.array([0.1, 0.2, 0.35])
    for k, r in enumerate(readings):
        track.add(k * 10_000_000, float(r))
    ang = track.angle_at(20_000_000)
    assert ang is not None
    np.testing.assert_allclose(track.R_base_imu(ang), head.R_base_imu(readings[2:])[0], atol=1e-12)
    with pytest.raises(ValueError, match="tilt"):
        HeadAngleTrack(0.0, R_head_imu=rz(np.array(0.1)))
