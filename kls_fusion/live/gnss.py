"""GNSS input of the live engine: fix classification, the reorder buffer, the innovation gate.

Classification: the batch estimators' rule, :func:`kls_fusion.estimation.inertial.preprocess.classify_gnss`
(NavSatStatus and covariance; see that module's docstring); here the covariance to use is
returned with the float down-weighting applied (divided by ``gnss.floating.weight``).

:class:`GnssQueue`: usable epochs wait, ordered by stamp, until the newest IMU sample is
``live.reorder_buffer_s`` later; stamps further than that from the newest IMU stamp are
dropped by :meth:`GnssQueue.check_clock` (three in a row: the clocks disagree).  The median
interval of the recent epochs is the GNSS period.

:class:`GnssGate`: an epoch is used when its innovation chi^2 (:func:`antenna_nis`, 3 dof:
the antenna position p + R l_gnss against the predicted state's covariance plus the fix
covariance) is at most ``live.gnss.gate_chi2``; after rejections for ``live.gnss.reset_s``
the state is taken to be wrong, not the receiver, and the epoch is accepted with its
covariance inflated to sit on the gate (docs/live_engine.md, "Model").
"""
from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.config import GnssConfig
from kls_fusion.estimation.inertial.preprocess import (
    QUALITY_FIXED,
    QUALITY_FLOAT,
    QUALITY_NAMES,
    QUALITY_NONE,
    QUALITY_SINGLE,
    classify_gnss,
)
from kls_fusion.geometry.so3 import hat
from kls_fusion.live.counters import EngineCounters
from kls_fusion.types import GnssFixes

if TYPE_CHECKING:
    from kls_fusion.live.smoother import Prediction

FIXED = QUALITY_FIXED
FLOAT = QUALITY_FLOAT
SINGLE = QUALITY_SINGLE
NONE = QUALITY_NONE
__all__ = ["FIXED", "FLOAT", "SINGLE", "NONE", "QUALITY_NAMES", "classify_fixes", "GnssEpoch", "GnssQueue",
           "ClockCheck", "GnssGate", "antenna_nis", "USED", "FORCED", "REJECTED"]
NS = 1_000_000_000

# an epoch in the queue: (stamp ns physical, arrival sequence, antenna ENU (3,) m, cov (3, 3) m^2, quality)
GnssEpoch = tuple[int, int, np.ndarray, np.ndarray, int]


def classify_fixes(fixes: GnssFixes, cfg: GnssConfig) -> tuple[np.ndarray, np.ndarray]:
    """(quality (n,) int8 FIXED/FLOAT/SINGLE/NONE, cov (n, 3, 3) ENU m^2 to use).

    The covariance is the cleaned one (floor, unknown ones replaced by the default sigmas)
    divided by the class weight for float epochs; epochs of weight 0 are SINGLE or NONE.
    """
    c = classify_gnss(fixes, cfg)
    cov = c.cov.copy()
    flt = c.quality == FLOAT
    quality = c.quality.copy()
    if cfg.floating.weight > 0:
        cov[flt] /= cfg.floating.weight
    else:
        quality[flt] = SINGLE
    return quality, cov


@dataclass
class ClockCheck:
    """What :meth:`GnssQueue.check_clock` found: ``ok`` (n,) the fixes to keep; ``ahead`` /
    ``behind`` the counts dropped for stamps ahead of / behind the IMU's; ``alarms_ns`` the
    offsets (ns, + ahead) of the fixes that made three in a row;
    ``stopped`` the check ended there (nothing kept); ``newest_good_ns`` the newest stamp
    within the buffer (None if none)."""

    ok: np.ndarray
    ahead: int = 0
    behind: int = 0
    alarms_ns: list[int] = field(default_factory=list)
    stopped: bool = False
    newest_good_ns: int | None = None


class GnssQueue:
    """The reorder buffer of usable GNSS epochs (a heap by stamp) and the recent intervals."""

    def __init__(self, reorder_ns: int, max_len: int = 4096) -> None:
        self.reorder_ns = reorder_ns
        self.max_len = max_len
        self.heap: list[GnssEpoch] = []
        self._seq = 0
        self.newest: int | None = None  # stamp of the newest usable epoch
        self.intervals: deque[int] = deque(maxlen=15)
        self.mismatch_run = 0  # fixes dropped in a row by check_clock
        self.mismatch_s = 0.0  # the last one's offset from the IMU's stamps (s, + ahead)

    def __len__(self) -> int:
        return len(self.heap)

    def clear(self) -> None:
        """Forget the epochs, the intervals and the mismatch run (an engine reset)."""
        self.heap = []
        self.newest = None
        self.intervals.clear()
        self.mismatch_run = 0

    def period_s(self) -> float:
        """Median interval of the recent usable epochs (s; nan before two)."""
        if not self.intervals:
            return float("nan")
        return float(np.median(np.fromiter(self.intervals, dtype=float))) / NS

    def note_stamps(self, t_ns: list[int]) -> None:
        """Usable epochs' stamps in arrival order: the newest and the intervals between them."""
        for t in t_ns:
            if self.newest is not None and t > self.newest:
                self.intervals.append(int(t) - self.newest)
            if self.newest is None or t > self.newest:
                self.newest = int(t)

    def add(self, t_ns: list[int], enu: np.ndarray, cov: np.ndarray, quality: list[int], after_ns: int | None,
            counters: EngineCounters) -> None:
        """Usable epochs (stamps, ENU (n, 3) m, cov (n, 3, 3) m^2, quality) into the buffer; those
        not after ``after_ns`` (the last keyframe) are dropped as ``gnss_late``."""
        self.note_stamps(t_ns)
        for t, e, cv, q in zip(t_ns, enu, cov, quality):
            if after_ns is not None and t <= after_ns:
                counters.gnss_late += 1
            else:
                self.push(t, e, cv, q)
        self.bound()  # a bounded buffer even if the IMU never comes

    def push(self, t_ns: int, enu: np.ndarray, cov: np.ndarray, quality: int) -> None:
        heapq.heappush(self.heap, (int(t_ns), self._seq, enu, cov, int(quality)))
        self._seq += 1

    def bound(self) -> None:
        """Keep the oldest half when the buffer exceeds ``max_len`` (the IMU never comes)."""
        if len(self.heap) > self.max_len:
            self.heap = heapq.nsmallest(self.max_len // 2, self.heap)[-(self.max_len // 2):]
            heapq.heapify(self.heap)

    def first_t(self) -> int | None:
        """Stamp of the oldest epoch waiting (None when empty)."""
        return self.heap[0][0] if self.heap else None

    def pop(self) -> GnssEpoch:
        return heapq.heappop(self.heap)

    def next_keyframe(self, kf_ns: int, wm_ns: int, period_ns: int, counters: EngineCounters) -> tuple[int, GnssEpoch | None] | None:
        """(time, epoch or None) of the keyframe after the one at kf_ns, with input up to the
        watermark wm_ns; None: wait for more.  A keyframe comes at the oldest waiting epoch
        when it lies within 1.5 keyframe periods, else one period after kf_ns once the
        watermark has passed 1.5 periods; epochs within half a period of kf_ns are skipped
        (``gnss_skipped``), epochs not after it dropped (``gnss_late``)."""
        heap = self.heap
        while True:
            while heap and heap[0][0] <= kf_ns:
                heapq.heappop(heap)
                counters.gnss_late += 1
            if heap and heap[0][0] <= wm_ns:
                t_g = heap[0][0]
                if t_g - kf_ns < period_ns // 2:
                    heapq.heappop(heap)
                    counters.gnss_skipped += 1
                    continue
                if t_g <= kf_ns + (3 * period_ns) // 2:
                    return t_g, heapq.heappop(heap)
            if wm_ns >= kf_ns + (3 * period_ns) // 2:
                return kf_ns + period_ns, None
            return None

    def check_clock(self, t_ns: np.ndarray, newest_phys_ns: int, *, stop_on_alarm: bool) -> ClockCheck:
        """Which fixes (stamps (n,) ns) lie within the reorder buffer of the newest IMU stamp
        (physical time); counts the others and the run of them.  At the third in a row the
        check records the offset in ``alarms_ns`` and, with ``stop_on_alarm``, ends keeping nothing."""
        d = (np.asarray(t_ns, dtype=np.int64) - newest_phys_ns)
        ok = np.abs(d) <= self.reorder_ns
        out = ClockCheck(ok=ok)
        for tt, dd, good in zip(np.asarray(t_ns).tolist(), d.tolist(), ok.tolist()):
            if good:
                self.mismatch_run = 0
                out.newest_good_ns = tt if out.newest_good_ns is None else max(out.newest_good_ns, tt)
                continue
            if dd > 0:
                out.ahead += 1
            else:
                out.behind += 1
            self.mismatch_run += 1
            self.mismatch_s = dd / NS
            if self.mismatch_run == 3:
                out.alarms_ns.append(dd)
                if stop_on_alarm:
                    out.stopped = True
                    out.ok = np.zeros(d.shape[0], dtype=bool)
                    return out
        return out


def antenna_nis(P: np.ndarray, R_map_imu: np.ndarray, p_map_imu: np.ndarray, l_imu_gnss: np.ndarray,
                enu: np.ndarray, cov_gnss: np.ndarray) -> float:
    """Innovation chi^2 (3 dof) of an antenna position ``enu`` (3,) m map with covariance
    ``cov_gnss`` (3, 3) against the predicted pose (R_map_imu, p_map_imu) whose covariance
    ``P`` (6, 6) is in ROS order (position, rotation about map axes); l_imu_gnss (3,) m imu axes."""
    lever = R_map_imu @ l_imu_gnss
    H = np.zeros((3, 6))
    H[:, 0:3] = np.eye(3)
    H[:, 3:6] = -hat(lever)
    S = H @ P @ H.T + cov_gnss
    r = enu - (p_map_imu + lever)
    return float(r @ np.linalg.solve(S, r))


USED, FORCED, REJECTED = "used", "forced", "rejected"


class GnssGate:
    """The chi^2 gate with its reset: ``gate_chi2`` (live.gnss.gate_chi2), ``reset_s``
    (live.gnss.reset_s) of rejections after which an epoch is forced in."""

    def __init__(self, gate_chi2: float, reset_s: float) -> None:
        self.gate = gate_chi2
        self.reset_ns = reset_s * NS
        self.reject_since_ns: int | None = None

    def clear(self) -> None:
        self.reject_since_ns = None

    def check(self, t_ns: int, pred: Prediction, l_imu_gnss: np.ndarray, enu: np.ndarray,
              cov: np.ndarray) -> tuple[str, float, np.ndarray]:
        """(verdict, chi^2, the covariance to use) of the antenna at ``enu`` (3,) m, cov (3, 3)
        m^2 at t_ns against the prediction ``pred`` of the imu pose, lever arm l_imu_gnss."""
        nav = pred.nav
        nis = antenna_nis(pred.pose_cov(), nav.attitude().matrix(), nav.position(), l_imu_gnss, enu, cov)
        verdict, cov_use = self.decide(t_ns, nis, cov)
        return verdict, nis, cov_use

    def decide(self, t_ns: int, nis: float, cov: np.ndarray) -> tuple[str, np.ndarray]:
        """(USED, FORCED or REJECTED, the covariance to use) for the epoch at t_ns with ``nis``."""
        if nis <= self.gate:
            self.reject_since_ns = None
            return USED, cov
        if self.reject_since_ns is None:
            self.reject_since_ns = t_ns
        if t_ns - self.reject_since_ns >= self.reset_ns:
            # a long run of rejections: the state is wrong, not the receiver; accept,
            # inflated so that this epoch sits on the gate
            self.reject_since_ns = None
            return FORCED, cov * (nis / self.gate)
        return REJECTED, cov
