"""The live engine's reports: why it is not tracking (words with numbers) and the flat health
summary for /diagnostics and replay reports (docs/live_engine.md, "Initialisation from any heading")."""
from __future__ import annotations

import math

import numpy as np

from kls_fusion.live.alignment_window import AlignmentWindow
from kls_fusion.live.counters import EngineCounters
from kls_fusion.live.gnss import GnssQueue
from kls_fusion.live.imu_buffer import NS, ImuBuffer
from kls_fusion.live.imu_timing import TimingEstimate
from kls_fusion.live.keyframe_step import KeyframeStep
from kls_fusion.live.propagation import OutputPropagator
from kls_fusion.live.smoother import SmootherSession
from kls_fusion.live.stamp_watch import StampWatch
from kls_fusion.live.states import PUBLISHING, WAITING


def not_aligned_reason(state: str, counters: EngineCounters, watch: StampWatch, gnss: GnssQueue,
                       window: AlignmentWindow, *, has_frame: bool, reorder_s: float) -> str | None:
    """Why the engine is not tracking, in words with numbers (None while tracking); ``has_frame``:
    the map origin is placed; ``reorder_s``: live.reorder_buffer_s."""
    if state in PUBLISHING:
        return None
    c, jumps = counters, watch.time_jumps
    since = f" since the reset at stamp {jumps[-1]['to_s']:.3f} s" if jumps else ""
    head = f"not aligned after {watch.elapsed_s():.1f} s of IMU{since}: "
    period = gnss.period_s()
    rate = f" at {1.0 / period:.1f} Hz GNSS" if math.isfinite(period) and period > 0 else ""
    if watch.newest is None:
        return head + "no IMU sample" + (f" ({c.gnss} GNSS fixes received)" if c.gnss else "")
    if c.gnss == 0:
        return head + "no GNSS fix received"
    if gnss.mismatch_run > 0:
        off = gnss.mismatch_s
        return head + (f"the GNSS stamps are {abs(off):.3f} s {'ahead of' if off > 0 else 'behind'} the IMU's "
                       f"(limit live.reorder_buffer_s {reorder_s:g} s); "
                       f"{c.gnss_clock_mismatch + c.gnss_late} fixes dropped")
    if not has_frame:
        return head + (f"none of {c.gnss} GNSS fixes is fixed (status >= gnss.fixed.min_status and sigma "
                       "<= gnss.fixed.max_sigma_h) to place the map origin; set frame.origin_lla")
    if c.gnss_low_quality >= c.gnss and state == WAITING:
        return head + f"none of {c.gnss} GNSS fixes is usable (single or no fix)"
    return head + window.reason(rate)


def health(state: str, counters: EngineCounters, session: SmootherSession, output: OutputPropagator,
           watch: StampWatch, buffer: ImuBuffer, gnss: GnssQueue, step: KeyframeStep, timing: TimingEstimate | None,
           reason: str | None, align_status: str) -> dict[str, float | str]:
    """A flat summary: state, smoother size, the counters, the output's sigmas and GNSS age, the
    IMU delay and calibration, the alignment (``reason`` or ``align_status``), the GNSS period
    and the 99th percentile of the last 200 update times."""
    slots, values = session.size()
    h: dict[str, float | str] = {"state": state, "factor_slots": slots, "values": values, **counters.__dict__}
    last, newest, last_gnss = output.last_pose, watch.newest, step.last_gnss_ns
    if last is not None and newest is not None:
        cov = last.cov
        h["sigma_position_m"] = float(math.sqrt(max(cov[0, 0] + cov[1, 1] + cov[2, 2], 0.0)))
        h["sigma_heading_deg"] = math.degrees(math.sqrt(max(cov[5, 5], 0.0)))
        age_ns = newest - buffer.delay_ns - (last_gnss or 0)
        h["gnss_age_s"] = age_ns / NS if last_gnss else float("inf")
    h["imu_delay_s"] = buffer.delay_ns / NS
    h.update(session.calibration_health(float(buffer.inv_scale[2])))
    h["timing_reversals"] = timing.n_reversals if timing else 0
    h["alignment"] = reason or align_status
    h["aligning_s"] = 0.0 if state in PUBLISHING else watch.elapsed_s()
    h["gnss_period_s"] = gnss.period_s()
    recent = list(step.log)[-200:]
    if recent:
        h["update_ms_p99"] = float(np.percentile([r.duration_s for r in recent], 99) * 1e3)
    return h
