"""The live engine's GNSS input alone: the reorder buffer, the keyframe schedule, the clock
check, the innovation chi^2 (its statistics against known pose and fix errors) and the gate."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.geometry import so3
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.gnss import FIXED, FORCED, REJECTED, USED, GnssGate, GnssQueue, antenna_nis

MS = 1_000_000
NS = 1_000_000_000


def _queue_with(stamps_ms: list[int]) -> GnssQueue:
    q = GnssQueue(reorder_ns=200 * MS)
    for i, t in enumerate(stamps_ms):
        q.push(t * MS, np.full(3, float(i)), np.eye(3), FIXED)
    return q


def test_epochs_leave_in_stamp_order_ties_in_arrival_order() -> None:
    rng = np.random.default_rng(1)
    stamps = rng.permutation(np.repeat(np.arange(0, 2000, 100), 2)).tolist()
    q = _queue_with(stamps)
    out = [q.pop() for _ in range(len(q))]
    assert [e[0] for e in out] == sorted(t * MS for t in stamps)
    for a, b in zip(out[:-1], out[1:]):
        if a[0] == b[0]:
            assert a[1] < b[1]  # arrival sequence
            assert stamps.index(a[0] // MS) == int(a[2][0])  # the first one pushed leaves first


def test_keyframe_schedule_at_epochs_and_between_them() -> None:
    """Period 100 ms, last keyframe at 0: an epoch before it is late, one within half a period
    is skipped, one within 1.5 periods is a keyframe; otherwise a keyframe every period until
    the watermark is 1.5 periods ahead."""
    q = _queue_with([-10, 30, 120, 400])
    c = EngineCounters()
    kf, wm, out = 0, 1000 * MS, []
    while (nxt := q.next_keyframe(kf, wm, 100 * MS, c)) is not None:
        kf = nxt[0]
        out.append((kf // MS, nxt[1] is not None))
    assert out == [(120, True), (220, False), (320, False), (400, True), (500, False), (600, False),
                   (700, False), (800, False), (900, False)]
    assert c.gnss_late == 1 and c.gnss_skipped == 1 and len(q) == 0


def test_an_epoch_past_the_watermark_waits() -> None:
    q = _queue_with([120])
    c = EngineCounters()
    assert q.next_keyframe(0, 100 * MS, 100 * MS, c) is None  # 120 ms not yet released, 150 ms not reached
    nxt = q.next_keyframe(0, 120 * MS, 100 * MS, c)
    assert nxt is not None and nxt[0] == 120 * MS and nxt[1] is not None and nxt[1][0] == 120 * MS


def test_period_is_the_median_interval() -> None:
    q = GnssQueue(reorder_ns=200 * MS)
    assert np.isnan(q.period_s())
    stamps = [0, 143, 286, 429, 1429, 1572]  # 7 Hz with one 1 s gap
    q.note_stamps([t * MS for t in stamps] + [100 * MS])  # an older stamp changes nothing
    assert q.period_s() == pytest.approx(0.143)
    assert q.newest == 1572 * MS


def test_clock_check_counts_and_alarms_at_the_third_in_a_row() -> None:
    q = GnssQueue(reorder_ns=200 * MS)
    newest = 10 * NS
    chk = q.check_clock(np.array([newest - 100 * MS, newest + 500 * MS, newest - 300 * MS]), newest, stop_on_alarm=True)
    assert chk.ok.tolist() == [True, False, False] and (chk.ahead, chk.behind) == (1, 1)
    assert chk.alarms_ns == [] and q.mismatch_run == 2 and chk.newest_good_ns == newest - 100 * MS
    chk = q.check_clock(np.array([newest + 400 * MS, newest]), newest, stop_on_alarm=True)
    assert chk.stopped and chk.alarms_ns == [400 * MS] and not chk.ok.any()  # the good fix after it is dropped too
    assert q.mismatch_s == pytest.approx(0.4) and q.mismatch_run == 3
    q.clear()
    chk = q.check_clock(np.array([newest + 1 * NS] * 3 + [newest] + [newest + 1 * NS] * 3), newest, stop_on_alarm=False)
    assert chk.alarms_ns == [1 * NS, 1 * NS] and chk.ok.tolist() == [False] * 3 + [True] + [False] * 3


def test_bound_keeps_the_oldest_half() -> None:
    q = GnssQueue(reorder_ns=0, max_len=8)
    for t in range(9, 0, -1):
        q.push(t, np.zeros(3), np.eye(3), FIXED)
    q.bound()
    assert sorted(e[0] for e in q.heap) == [1, 2, 3, 4]


def test_antenna_nis_is_chi2_with_3_dof_for_errors_drawn_from_the_covariances() -> None:
    """Pose errors drawn from P (position, rotation about map axes), fix errors from the fix
    covariance: the innovation chi^2 averages 3 and exceeds the 99 % quantile 1 % of the time."""
    rng = np.random.default_rng(7)
    l_imu_gnss = np.array([0.15, 0.05, 0.30])
    R = so3.exp(np.array([0.1, -0.2, 2.0]))
    p = np.array([10.0, -5.0, 1.0])
    A = rng.normal(size=(6, 6)) * np.r_[[0.01] * 3, [0.03] * 3][:, None]  # 1 cm, 30 mrad: 1 cm at the antenna
    P = A @ A.T
    cov_g = np.diag([0.012, 0.012, 0.025]) ** 2
    n = 4000
    d = rng.multivariate_normal(np.zeros(6), P, n)
    e = rng.multivariate_normal(np.zeros(3), cov_g, n)
    nis = np.empty(n)
    for i in range(n):
        R_true, p_true = so3.exp(d[i, 3:6]) @ R, p + d[i, 0:3]  # the estimate R, p is off by d
        enu = p_true + R_true @ l_imu_gnss + e[i]
        nis[i] = antenna_nis(P, R, p, l_imu_gnss, enu, cov_g)
    assert nis.mean() == pytest.approx(3.0, abs=0.15)
    assert np.mean(nis > 11.345) == pytest.approx(0.01, abs=0.006)
    # without the rotation's share of the covariance the same errors look too large
    keep_position = np.diag(np.r_[[1.0] * 3, [0.0] * 3])
    P_pos = keep_position @ P @ keep_position
    without = [antenna_nis(P_pos, R, p, l_imu_gnss, p + d[i, 0:3] + so3.exp(d[i, 3:6]) @ R @ l_imu_gnss + e[i], cov_g)
               for i in range(1000)]
    assert np.mean(without) > 4.0


def test_gate_rejects_then_forces_after_the_reset_time() -> None:
    gate = GnssGate(gate_chi2=16.0, reset_s=2.0)
    cov = np.eye(3) * 1e-4
    assert gate.decide(0, 3.0, cov)[0] == USED
    verdicts = [gate.decide(t * 100 * MS, 64.0, cov)[0] for t in range(1, 22)]  # 0.1 .. 2.1 s
    assert verdicts == [REJECTED] * 20 + [FORCED]  # forced 2 s after the first rejection
    v, cov_f = gate.decide(int(2.2 * NS), 64.0, cov)
    assert v == REJECTED and np.allclose(cov_f, cov)  # a new run starts
    assert gate.decide(int(2.3 * NS), 1.0, cov)[0] == USED and gate.reject_since_ns is None
    gate.clear()
    gate.decide(0, 64.0, cov)
    v, cov_f = gate.decide(2 * NS, 64.0, cov)
    assert v == FORCED and np.allclose(cov_f, cov * 4.0)  # inflated to sit on the gate: 64 / 4 = 16
