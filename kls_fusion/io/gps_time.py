"""One time base for every output: ROS / Unix time (UTC-based int64 ns) to GPS time.

GPS time counts SI seconds since 1980-01-06 00:00:00 UTC without leap seconds, so it runs ahead of
UTC by the leap seconds inserted since (18 s since 2017-01-01, the last one to date).  Every writer
(LAS gps_time, SBET and its accuracy file, CSV, trajectory bag) converts through this module's table,
so a trajectory and its points stay on one clock for data of any date since 1981.

- GPS seconds: seconds since the GPS epoch (float64);
- Adjusted Standard GPS Time (LAS 1.4 global encoding bit 0): GPS seconds - 1e9;
- GPS week and seconds of week (SBET): week = floor(GPS seconds / 604800).
"""
from __future__ import annotations

import numpy as np

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06 00:00:00 UTC in Unix seconds
SECONDS_PER_WEEK = 604_800
_NS = 1_000_000_000

# UTC instants (Unix seconds) from which GPS - UTC grew by one second (IERS Bulletin C)
LEAP_SECOND_DATES_UNIX_S = np.array(
    [
        362_793_600,  # 1981-07-01
        394_329_600,  # 1982-07-01
        425_865_600,  # 1983-07-01
        489_024_000,  # 1985-07-01
        567_993_600,  # 1988-01-01
        631_152_000,  # 1990-01-01
        662_688_000,  # 1991-01-01
        709_948_800,  # 1992-07-01
        741_484_800,  # 1993-07-01
        773_020_800,  # 1994-07-01
        820_454_400,  # 1996-01-01
        867_715_200,  # 1997-07-01
        915_148_800,  # 1999-01-01
        1_136_073_600,  # 2006-01-01
        1_230_768_000,  # 2009-01-01
        1_341_100_800,  # 2012-07-01
        1_435_708_800,  # 2015-07-01
        1_483_228_800,  # 2017-01-01
    ],
    dtype=np.int64,
)


def leap_seconds(t_ns: np.ndarray) -> np.ndarray:
    """GPS - UTC (int64 s, (n,)) at Unix times t_ns (int64 ns, (n,))."""
    t_s = np.asarray(t_ns, dtype=np.int64) // _NS
    return np.searchsorted(LEAP_SECOND_DATES_UNIX_S, t_s, side="right").astype(np.int64)


def unix_ns_to_gps_ns(t_ns: np.ndarray) -> np.ndarray:
    """Unix ns (n,) -> int64 GPS nanoseconds since the GPS epoch (n,), exact."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    return t_ns - GPS_EPOCH_UNIX_S * _NS + leap_seconds(t_ns) * _NS


def _seconds(ns: np.ndarray) -> np.ndarray:
    """int64 ns -> float64 s with the integer part formed exactly."""
    whole = ns // _NS
    out: np.ndarray = whole.astype(np.float64) + (ns - whole * _NS).astype(np.float64) * 1e-9
    return out


def unix_ns_to_gps_seconds(t_ns: np.ndarray) -> np.ndarray:
    """Unix ns (n,) -> GPS seconds since the GPS epoch (n,) float64."""
    return _seconds(unix_ns_to_gps_ns(t_ns))


def unix_ns_to_gps_week(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unix ns (n,) -> (GPS week (n,) int64, seconds of week (n,) float64)."""
    g = unix_ns_to_gps_ns(t_ns)
    week = g // (SECONDS_PER_WEEK * _NS)
    return week, _seconds(g - week * SECONDS_PER_WEEK * _NS)


def unix_ns_to_adjusted_gps(t_ns: np.ndarray) -> np.ndarray:
    """Unix ns (n,) -> Adjusted Standard GPS Time s (n,) float64 (GPS seconds - 1e9), exact to
    float64 rounding (about 6e-8 s for current dates)."""
    return _seconds(unix_ns_to_gps_ns(t_ns) - _NS * _NS)


def adjusted_gps_to_unix_ns(gps_time: np.ndarray) -> np.ndarray:
    """Inverse of :func:`unix_ns_to_adjusted_gps`: seconds (n,) -> int64 Unix ns (n,)."""
    g = np.asarray(gps_time, dtype=np.float64)
    whole = np.floor(g)
    rel_ns = whole.astype(np.int64) * _NS + np.round((g - whole) * 1e9).astype(np.int64)
    t_ns = rel_ns + (GPS_EPOCH_UNIX_S + _NS) * _NS
    # leap seconds counted at the GPS-time instant (GPS = UTC + leap)
    leap_gps = LEAP_SECOND_DATES_UNIX_S + np.arange(1, len(LEAP_SECOND_DATES_UNIX_S) + 1)
    leap = np.searchsorted(leap_gps, t_ns // _NS, side="right").astype(np.int64)
    out: np.ndarray = t_ns - leap * _NS
    return out
