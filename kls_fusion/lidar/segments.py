"""Segmentation of the point stream by acquisition time: one segment per half (or full) head rotation.

The head angle comes from the encoder (:class:`~kls_fusion.types.FrameAngles`).  The
angle is unwrapped and its path length ``sum |d angle|`` accumulated: a segment ends when it
reaches pi (``lidar.segments.sweep = "half"``) or 2 pi (``"full"``).  A reversal of the rotation
direction also ends a segment (the next one starts a fresh sweep, so a segment never sees
the same directions twice); a trailing piece shorter than ``lidar.segments.min_fraction`` of
a sweep is merged into the segment before it.  While the head stands still (rate below
``lidar.segments.min_rate_deg_s``), or where no encoder data exist, segments are fixed time
windows of ``lidar.segments.static_window_s``.  The two rules mix: progress per encoder
interval is ``|d angle| / sweep`` when rotating and ``dt / window`` when not, and a segment
closes when its progress reaches 1.  Gaps in the encoder stream longer than
``lidar.segments.max_gap_s`` close a segment too.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.types import Container, FrameAngles, Scan

if TYPE_CHECKING:
    from kls_fusion.config import LidarConfig


@dataclass(frozen=True, eq=False)
class Segments(Container):
    """Time segments [t_ns, t_end_ns) of the point stream, in time order, without gaps between
    consecutive segments of one encoder run.

    t_ns: (k,) int64 start; t_end_ns: (k,) int64 end (exclusive); direction: (k,) int8
    rotation sense (+1, -1; 0 for a static window); sweep: (k,) float64 head angle path
    length covered (rad).
    """

    t_ns: np.ndarray
    t_end_ns: np.ndarray
    direction: np.ndarray
    sweep: np.ndarray

    def __post_init__(self) -> None:
        self._check(t_end_ns=(), direction=(), sweep=())

    @property
    def duration_s(self) -> np.ndarray:
        """(k,) segment lengths in seconds."""
        return (self.t_end_ns - self.t_ns).astype(float) * 1e-9


def _static_windows(t0: int, t1: int, window_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows of ``window_ns`` covering [t0, t1); a short last window is merged into the one before."""
    if t1 <= t0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n = max(1, int(round((t1 - t0) / window_ns)))
    edges = t0 + np.round(np.arange(n + 1) * ((t1 - t0) / n)).astype(np.int64)
    edges[-1] = t1
    return edges[:-1], edges[1:]


def make_segments(
    frame_angles: FrameAngles | None,
    cfg: LidarConfig,
    *,
    t_start_ns: int | None = None,
    t_end_ns: int | None = None,
) -> Segments:
    """Segments from the encoder angles (see the module docstring for the rules).

    Args:
        frame_angles: head angle (rad, may wrap) at int64 ns times, or None (no encoder:
            static windows only).
        cfg: the ``lidar`` config section (``cfg.segments``: sweep, static_window_s,
            min_rate_deg_s, min_fraction, max_gap_s).
        t_start_ns, t_end_ns: time span to cover (e.g. the first/last point time); parts
            outside the encoder data become static windows.  Default: the encoder span.
    """
    sweep_target = np.pi if cfg.segments.sweep == "half" else 2.0 * np.pi
    window_ns = int(round(cfg.segments.static_window_s * 1e9))
    if window_ns <= 0:
        raise DataError("lidar.segments.static_window_s must be positive")
    min_rate = np.deg2rad(cfg.segments.min_rate_deg_s)
    max_gap_ns = int(round(cfg.segments.max_gap_s * 1e9))
    starts: list[np.ndarray] = []
    ends: list[np.ndarray] = []
    dirs: list[np.ndarray] = []
    sweeps: list[np.ndarray] = []

    def add_static(a: int, b: int) -> None:
        s0, s1 = _static_windows(a, b, window_ns)
        starts.append(s0)
        ends.append(s1)
        dirs.append(np.zeros(s0.shape, np.int8))
        sweeps.append(np.zeros(s0.shape))

    if frame_angles is None or len(frame_angles) < 2:
        if t_start_ns is None or t_end_ns is None:
            raise DataError("no frame angles: make_segments needs t_start_ns and t_end_ns for static windows")
        add_static(int(t_start_ns), int(t_end_ns))
        return _join(starts, ends, dirs, sweeps)

    order = np.argsort(frame_angles.t_ns, kind="stable")
    t = frame_angles.t_ns[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t = t[keep]
    theta = np.unwrap(frame_angles.angle[order][keep])
    if t.shape[0] < 2:
        raise DataError("frame angles: fewer than 2 distinct stamps")
    lo = int(t[0]) if t_start_ns is None else int(t_start_ns)
    hi = int(t[-1]) if t_end_ns is None else int(t_end_ns)
    if lo < t[0]:
        add_static(lo, int(t[0]))

    dth = np.diff(theta)
    dt_ns = np.diff(t)
    rate = dth / (dt_ns * 1e-9)
    rotating = np.abs(rate) >= min_rate
    sign = np.where(rotating, np.sign(rate), 0.0)
    # a reversal: the sense of consecutive rotating intervals changes
    rot_idx = np.flatnonzero(rotating)
    flips = rot_idx[1:][sign[rot_idx[1:]] != sign[rot_idx[:-1]]]
    gaps = np.flatnonzero(dt_ns > max_gap_ns)
    inc = np.where(rotating, np.abs(dth) / sweep_target, dt_ns / window_ns)
    inc[gaps] = 0.0
    # runs of intervals [b0, b1) between reversals and gaps; a gap interval gets static windows
    gap_set = set(gaps.tolist())
    breaks = np.unique(np.concatenate([[0], flips, gaps, gaps + 1, [dth.shape[0]]]))
    for b0, b1 in zip(breaks[:-1], breaks[1:]):
        if b1 - b0 == 1 and int(b0) in gap_set:
            add_static(int(t[b0]), int(t[b1]))
            continue
        prog = np.concatenate([[0.0], np.cumsum(inc[b0:b1])])  # at samples b0 .. b1
        total = prog[-1]
        n_full = int(np.floor(total + 1e-12))
        levels = np.arange(1, n_full + 1, dtype=float)
        if n_full >= 1 and total - n_full < cfg.segments.min_fraction:
            levels = levels[:-1]  # the short tail joins the last full segment
        j = np.clip(np.searchsorted(prog, levels, side="left"), 1, prog.shape[0] - 1)  # prog[j-1] < L <= prog[j]
        frac = (levels - prog[j - 1]) / np.maximum(prog[j] - prog[j - 1], 1e-300)
        tb = t[b0 + j - 1] + np.round(frac * dt_ns[b0 + j - 1]).astype(np.int64)
        edges = np.concatenate([[t[b0]], tb, [t[b1]]]).astype(np.int64)
        run_sign = sign[b0:b1][rotating[b0:b1]]
        direction = int(np.sign(run_sign.sum())) if run_sign.size else 0
        th_edges = np.interp((edges - t[0]).astype(float), (t - t[0]).astype(float), theta)
        starts.append(edges[:-1])
        ends.append(edges[1:])
        dirs.append(np.full(edges.shape[0] - 1, direction, np.int8))
        sweeps.append(np.abs(np.diff(th_edges)))
    if hi > t[-1]:
        add_static(int(t[-1]), hi)
    return _join(starts, ends, dirs, sweeps)


def _join(starts: list, ends: list, dirs: list, sweeps: list) -> Segments:  # type: ignore[type-arg]
    if not starts:
        z = np.zeros(0, np.int64)
        return Segments(z, z.copy(), np.zeros(0, np.int8), np.zeros(0))
    s = np.concatenate(starts).astype(np.int64)
    e = np.concatenate(ends).astype(np.int64)
    d = np.concatenate(dirs).astype(np.int8)
    w = np.concatenate(sweeps).astype(float)
    keep = e > s
    order = np.argsort(s[keep], kind="stable")
    return Segments(s[keep][order], e[keep][order], d[keep][order], w[keep][order])


def assign_segments(t_ns: np.ndarray, segments: Segments) -> np.ndarray:
    """(n,) int64 segment index of each time, -1 where no segment covers it."""
    t = np.asarray(t_ns, dtype=np.int64)
    k = np.searchsorted(segments.t_ns, t, side="right") - 1
    ok = k >= 0
    kk = np.where(ok, k, 0)
    ok &= t < segments.t_end_ns[kk] if len(segments) else False
    return np.where(ok, k, -1).astype(np.int64)


def split_by_segment(scans: Iterable[Scan], segments: Segments) -> Iterator[tuple[int, Scan]]:
    """Regroup a time-ordered stream of Scans (e.g. one per PointCloud2) into one Scan per segment.

    Streaming: a segment is yielded as soon as a scan with points of a later segment has
    arrived (scans are assumed ordered by their first point time; points of one scan may
    be in any order).  Points in no segment are dropped.  Yields (segment index, Scan) in
    increasing segment order; the Scan's points are sorted by time.
    """
    pending: dict[int, list[Scan]] = {}

    def flush(upto: int) -> Iterator[tuple[int, Scan]]:
        for sid in sorted(k for k in pending if k < upto):
            parts = pending.pop(sid)
            scan = parts[0] if len(parts) == 1 else Scan.concat(parts)
            t = scan.t_ns
            if t.shape[0] > 1 and not np.all(t[1:] >= t[:-1]):  # sort only what is out of time order
                scan = scan.select(np.argsort(t, kind="stable"))
            yield sid, scan

    for scan in scans:
        if len(scan) == 0:
            continue
        sid = assign_segments(scan.t_ns, segments)
        ids = np.unique(sid[sid >= 0])
        if ids.size == 1:
            pending.setdefault(int(ids[0]), []).append(scan)
        else:
            for k in ids:
                pending.setdefault(int(k), []).append(scan.select(sid == k))
        if ids.size:
            yield from flush(int(ids.min()))
    yield from flush(np.iinfo(np.int64).max)
