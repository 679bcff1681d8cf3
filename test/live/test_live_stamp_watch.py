"""The IMU clock watch alone: a clock that jumps back against late samples, gaps the head
turns too far across, and the sentences and records of each."""
from __future__ import annotations

import numpy as np

from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.stamp_watch import StampWatch

NS = 1_000_000_000
MS = 1_000_000


def test_increasing_stamps_after_a_step_back_are_a_jump_after_0_1_s() -> None:
    w = StampWatch(reorder_s=0.2, max_jump_s=1.0)
    w.newest = 10 * NS
    c = EngineCounters(imu=4000, imu_late=2, imu_out_of_order=5)
    g, a = np.zeros(3), np.zeros(3)
    t0 = 9_750 * MS  # 0.25 s back, beyond the 0.2 s reorder window
    assert w.is_behind(t0) and not w.is_behind(9_900 * MS)
    out = []
    for k in range(41):  # 400 Hz for 0.1 s
        t = t0 + k * 2_500_000
        assert w.is_behind(t)  # past 9.8 s within the reorder window, but continuing the run
        c.imu += 1
        run = w.backward(t, g, a, c)
        if run is None:
            c.imu_late += 1  # what the engine counts them as meanwhile
        out.append(run)
    assert all(r is None for r in out[:-1]) and out[-1] is not None and len(out[-1]) == 41
    assert out[-1][0][0] == t0 and (c.imu, c.imu_late, c.imu_out_of_order) == (4000, 2, 5)


def test_a_stamp_that_goes_back_again_restarts_the_run() -> None:
    w = StampWatch(reorder_s=0.2, max_jump_s=1.0)
    w.newest = 10 * NS
    c = EngineCounters()
    z = np.zeros(3)
    for k in range(30):
        assert w.backward(8 * NS + k * 2_500_000, z, z, c) is None
    for k in range(40):  # a new run from 7 s: 40 samples span 97.5 ms, not yet a jump
        assert w.backward(7 * NS + k * 2_500_000, z, z, c) is None
    w.forward()  # an in-order sample ends any run
    assert not w.is_behind(9_900 * MS)


def test_gaps_are_bridged_unless_the_head_turns_more_than_45_deg() -> None:
    w = StampWatch(reorder_s=0.2, max_jump_s=1.0)
    w.newest = 10 * NS
    g = np.array([0.0, 0.0, np.radians(150.0)])
    assert not w.unbridgeable_gap(10 * NS, 10 * NS + 150 * MS, g, g, "tracking")  # 22.5 deg
    assert not w.unbridgeable_gap(10 * NS, 10 * NS + 500 * MS, g, np.full(3, np.nan), "tracking")
    assert not w.events and not w.time_jumps
    assert w.unbridgeable_gap(10 * NS, 10 * NS + 500 * MS, g, None, "tracking")  # 75 deg
    assert "75 deg of rotation across it" in w.events[-1]
    assert w.time_jumps == [{"topic": "IMU", "from_s": 10.0, "to_s": 10.5, "jump_s": 0.5, "state": "tracking",
                             "gap": True}]


def test_jumps_and_clock_alarms_are_said_with_the_limits() -> None:
    w = StampWatch(reorder_s=0.2, max_jump_s=1.0)
    w.jump("IMU", 10 * NS, 8 * NS, "tracking", True)
    assert w.events[-1] == ("IMU stamps jumped back 2.000 s at stamp 10.000 s (beyond the reorder buffer "
                            "live.reorder_buffer_s 0.2 s): engine reset, aligning again")
    w.jump("IMU", 10 * NS, 12 * NS, "aligning", False)
    assert "forward 2.000 s" in w.events[-1] and "live.max_time_jump_s 1 s" in w.events[-1]
    w.newest = 12 * NS
    w.clock_alarm(-300 * MS, "tracking", True)
    assert w.events[-1].startswith("at IMU stamp 12.000 s: GNSS stamps 0.300 s behind the newest IMU stamp")
    assert w.events[-1].endswith("; engine reset")
    assert [j["topic"] for j in w.time_jumps] == ["IMU", "IMU", "GNSS"] and w.time_jumps[-1]["jump_s"] == -0.3
    w.clear()
    assert w.newest is None and len(w.events) == 3  # the record outlives a reset
