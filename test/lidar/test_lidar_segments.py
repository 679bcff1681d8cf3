"""Segments per half/full head rotation from the encoder, reversals, a static head, streaming regrouping."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.errors import DataError
from kls_fusion.lidar.segments import Segments, assign_segments, make_segments, split_by_segment
from kls_fusion.types import FrameAngles, Scan

T0 = 1_700_000_000_000_000_000
W = np.deg2rad(150.0)


def _angles(theta_fn, duration: float, rate: float = 100.0, noise: float = 0.0, seed: int = 0) -> FrameAngles:
    t = np.arange(int(duration * rate) + 1) / rate
    th = theta_fn(t) + np.random.default_rng(seed).normal(0.0, noise, t.shape)
    return FrameAngles(t_ns=T0 + np.round(t * 1e9).astype(np.int64), angle=np.angle(np.exp(1j * th)))


def _lidar(**segments: object):  # type: ignore[no-untyped-def]
    return replace(Config(), lidar={"segments": segments}).lidar


def test_half_rotations_at_constant_rate_with_wrapped_encoder() -> None:
    seg = make_segments(_angles(lambda t: 0.3 + W * t, 12.0, noise=1e-4), _lidar())
    half = np.pi / W  # 1.2 s
    inner = seg.select(np.arange(len(seg) - 1))  # the last one holds the remainder
    np.testing.assert_allclose(inner.duration_s, half, atol=0.01)
    np.testing.assert_allclose(inner.sweep, np.pi, atol=0.01)
    assert len(seg) == 10 and np.all(seg.direction == 1)
    np.testing.assert_array_equal(seg.t_ns[1:], seg.t_end_ns[:-1])  # contiguous
    full = make_segments(_angles(lambda t: W * t, 12.0), _lidar(sweep="full"))
    np.testing.assert_allclose(full.sweep[:-1], 2 * np.pi, atol=0.01)


def test_reversal_closes_a_segment_and_each_segment_turns_one_way() -> None:
    # +150 deg/s for 3 s, a 0.4 s braking/reversal, then -150 deg/s
    def theta(t: np.ndarray) -> np.ndarray:
        t_r, tb = 3.0, 0.4
        up = W * np.minimum(t, t_r)
        tt = np.clip(t - t_r, 0.0, tb)
        brake = W * tt - W / tb * tt**2  # rate goes +W -> -W over tb
        down = -W * np.maximum(t - t_r - tb, 0.0)
        return up + brake + down

    seg = make_segments(_angles(theta, 7.0), _lidar())
    t_rev = T0 + int((3.0 + 0.2) * 1e9)  # rate crosses zero here
    assert np.any(np.abs(seg.t_ns - t_rev) <= 20_000_000)  # a segment starts at the reversal
    assert set(seg.direction.tolist()) == {1, -1}
    assert np.all(seg.sweep <= np.pi * (1.0 + 0.25) + 0.02)
    before = seg.t_end_ns <= t_rev + 20_000_000
    assert np.all(seg.direction[before] == 1) and np.all(seg.direction[~before] == -1)


def test_static_head_and_missing_encoder_give_time_windows() -> None:
    cfg = _lidar(static_window_s=1.2)
    seg = make_segments(_angles(lambda t: 0.5 + 0 * t, 6.0, noise=2e-4), cfg)
    np.testing.assert_allclose(seg.duration_s, 1.2, atol=1e-6)
    assert len(seg) == 5 and np.all(seg.direction == 0)
    seg2 = make_segments(None, cfg, t_start_ns=T0, t_end_ns=T0 + int(3.7e9))
    assert seg2.t_ns[0] == T0 and seg2.t_end_ns[-1] == T0 + int(3.7e9)
    np.testing.assert_allclose(seg2.duration_s, 3.7 / 3, atol=1e-6)
    with pytest.raises(DataError):
        make_segments(None, cfg)


def test_encoder_gap_and_span_outside_the_encoder_are_covered() -> None:
    fa = _angles(lambda t: W * t, 6.0)
    keep = (fa.t_ns < T0 + int(2e9)) | (fa.t_ns > T0 + int(3.5e9))
    seg = make_segments(fa.select(keep), _lidar(), t_start_ns=T0 - int(1e9), t_end_ns=T0 + int(7e9))
    assert seg.t_ns[0] == T0 - int(1e9) and seg.t_end_ns[-1] == T0 + int(7e9)
    gap = (seg.t_ns >= T0 + int(2e9) - 20_000_000) & (seg.t_end_ns <= T0 + int(3.5e9) + 20_000_000)
    assert gap.any() and np.all(seg.direction[gap] == 0)
    np.testing.assert_array_equal(seg.t_ns[1:], seg.t_end_ns[:-1])  # the whole span, no holes


def test_assign_and_split_by_segment_stream() -> None:
    seg = make_segments(_angles(lambda t: W * t, 6.0), _lidar())
    rng = np.random.default_rng(5)
    # 100 messages of 20 ms, points unordered inside a message
    scans = []
    for k in range(100):
        t = T0 + k * 20_000_000 + rng.permutation(1000) * 20_000
        scans.append(Scan(t_ns=t.astype(np.int64), xyz=rng.normal(size=(1000, 3)), intensity=np.zeros(1000, np.float32)))
    allpts = Scan.concat(scans)
    sid = assign_segments(allpts.t_ns, seg)
    out = list(split_by_segment(iter(scans), seg))
    ids = [k for k, _ in out]
    assert ids == sorted(set(sid[sid >= 0].tolist()))
    for k, sc in out:
        assert np.all(np.diff(sc.t_ns) >= 0)
        assert np.all((sc.t_ns >= seg.t_ns[k]) & (sc.t_ns < seg.t_end_ns[k]))
        assert len(sc) == int(np.sum(sid == k))
    assert assign_segments(np.array([T0 - 1, T0 + int(100e9)], dtype=np.int64), seg).tolist() == [-1, -1]
    empty = Segments(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8), np.zeros(0))
    assert assign_segments(np.array([T0], dtype=np.int64), empty).tolist() == [-1]
