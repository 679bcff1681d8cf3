"""The live engine's records: event counts since the start and one record per smoother update."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class EngineCounters:
    """Event counts since the engine started (every part counts its own events here)."""

    imu: int = 0
    imu_late: int = 0
    imu_duplicate: int = 0
    imu_out_of_order: int = 0
    imu_gaps: int = 0
    gnss: int = 0
    gnss_used: int = 0
    gnss_rejected: int = 0
    gnss_forced: int = 0
    gnss_late: int = 0
    gnss_low_quality: int = 0
    gnss_skipped: int = 0
    encoder: int = 0
    keyframes: int = 0
    restarts: int = 0
    update_failures: int = 0
    alignments: int = 0
    alignment_attempts: int = 0
    time_jump_resets: int = 0
    gnss_clock_mismatch: int = 0
    timing_updates: int = 0
    nhc_factors: int = 0
    zupt_factors: int = 0


@dataclass
class KeyframeRecord:
    """One smoother update: physical time, wall duration (s), whether it carried a GNSS factor,
    the GNSS innovation chi^2, and the update's CPU time in this thread (s; unlike the wall
    time not inflated by other processes on a loaded machine)."""

    t_ns: int
    duration_s: float
    gnss: bool
    nis: float = float("nan")
    cpu_s: float = float("nan")
