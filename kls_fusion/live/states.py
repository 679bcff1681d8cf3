"""The live engine's states and their codes (the ``state`` of a pose, /diagnostics, replay reports)."""
from __future__ import annotations

WAITING = "waiting"  # no usable GNSS yet
ALIGNING = "aligning"
TRACKING = "tracking"
DEAD_RECKONING = "dead_reckoning"  # tracking without accepted GNSS for > live.gnss.outage_s (>= 2.5 GNSS periods)
STATE_CODES = {WAITING: 0, ALIGNING: 1, TRACKING: 2, DEAD_RECKONING: 3}
PUBLISHING = (TRACKING, DEAD_RECKONING)  # the states in which poses are published
