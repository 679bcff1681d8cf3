"""The one time base: leap seconds by date, GPS seconds, week / seconds of week, LAS adjusted GPS time;
the CSV, SBET and LAS of one trajectory carry the same GPS time for data of any date."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.io.gps_time import (
    adjusted_gps_to_unix_ns,
    leap_seconds,
    unix_ns_to_adjusted_gps,
    unix_ns_to_gps_seconds,
    unix_ns_to_gps_week,
)

NS = 10**9


def test_leap_seconds_by_date() -> None:
    # GPS - UTC: 0 at the GPS epoch, 13 in 2000, 14 in 2006, 15 in 2009, 16 mid-2012, 17 mid-2015, 18 since 2017
    dates = np.array([315_964_800, 946_684_800, 1_136_073_600, 1_230_768_000, 1_341_100_800, 1_435_708_800,
                      1_483_228_799, 1_483_228_800, 1_766_000_000], dtype=np.int64) * NS
    np.testing.assert_array_equal(leap_seconds(dates), [0, 13, 14, 15, 16, 17, 17, 18, 18])


def test_gps_seconds_and_week() -> None:
    # 2017-01-01 00:00:00 UTC = GPS week 1930, seconds of week 18 (Sunday 00:00:18 GPS)
    t = np.array([1_483_228_800 * NS])
    assert unix_ns_to_gps_seconds(t)[0] == 1_483_228_800 - 315_964_800 + 18
    week, sow = unix_ns_to_gps_week(t)
    assert week[0] == 1930 and sow[0] == 18.0
    # 2014-06-01 12:00:00.25 UTC (16 leap seconds then): a fixed 18 s would put it 2 s off
    t14 = np.array([1_401_624_000 * NS + 250_000_000])
    assert unix_ns_to_gps_seconds(t14)[0] == 1_401_624_000.25 - 315_964_800 + 16
    week, sow = unix_ns_to_gps_week(t14)
    assert week[0] * 604_800 + sow[0] == unix_ns_to_gps_seconds(t14)[0]
    assert 0.0 <= sow[0] < 604_800.0


@settings(max_examples=200, deadline=None)
@given(t_s=st.integers(400_000_000, 2_000_000_000), frac_ns=st.integers(0, NS - 1))
def test_adjusted_gps_round_trip(t_s: int, frac_ns: int) -> None:
    t = np.array([t_s * NS + frac_ns], dtype=np.int64)
    g = unix_ns_to_adjusted_gps(t)
    assert g[0] == unix_ns_to_gps_seconds(t)[0] - 1e9 or abs(g[0] - (unix_ns_to_gps_seconds(t)[0] - 1e9)) < 1e-6
    assert abs(int(adjusted_gps_to_unix_ns(g)[0]) - int(t[0])) <= 300  # float64 resolution of ~1e9 s


def test_csv_sbet_and_las_share_the_gps_time_before_2017(tmp_path: Path) -> None:
    from kls_fusion.geometry import so3
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.io.clouds import CloudCRS, read_cloud, write_cloud
    from kls_fusion.io.trajectory_formats import read_sbet, write_geodetic_csv, write_sbet
    from kls_fusion.types import PoseSamples

    t = (1_401_624_000 + np.arange(5)) * NS  # 2014: 16 leap seconds
    poses = PoseSamples(t.astype(np.int64), np.zeros((5, 3)), np.tile(so3.rotvec_to_quat(np.zeros(3)), (5, 1)))
    frame = LocalFrame([48.1, 11.6, 520.0])
    write_geodetic_csv(tmp_path / "t.csv", poses, frame)
    write_sbet(tmp_path / "t.sbet", poses, frame)
    csv_t = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1, usecols=0)
    sbet_sow = read_sbet(tmp_path / "t.sbet")[:, 0]
    np.testing.assert_allclose(csv_t, unix_ns_to_gps_seconds(t), atol=1e-6)
    np.testing.assert_allclose(np.mod(csv_t, 604_800.0), sbet_sow, atol=1e-6)
    write_cloud(tmp_path / "c.laz", np.zeros((5, 3)), crs=CloudCRS(origin_lla=tuple(frame.origin_lla)), t_ns=t)
    las_t = read_cloud(tmp_path / "c.laz").gps_time
    np.testing.assert_allclose(las_t + 1e9, csv_t, atol=1e-6)
