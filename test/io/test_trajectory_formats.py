"""Geodetic CSV and SBET: navigation angles of known attitudes, GPS time, round trip."""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.io.geodesy import LocalFrame
from kls_fusion.io.trajectory_formats import (
    navigation_angles,
    read_sbet,
    unix_ns_to_gps_seconds,
    write_geodetic_csv,
    write_sbet,
)
from msg_adapters.containers import PoseSamples

FRAME = LocalFrame([48.1, 11.6, 520.0])


def _poses(yaw_enu: float, roll: float = 0.0, pitch: float = 0.0) -> PoseSamples:
    R = so3.euler_zyx_to_matrix(np.array([roll]), np.array([pitch]), np.array([yaw_enu]))
    return PoseSamples(np.array([1_700_000_000 * 10**9], np.int64), np.zeros((1, 3)), so3.matrix_to_quat(R))


def test_heading_conventions() -> None:
    # imu x axis pointing north (ENU yaw 90 deg) -> heading 0; pointing east -> heading 90 deg
    _, ang, _ = navigation_angles(_poses(np.pi / 2), FRAME)
    assert np.allclose(np.degrees(ang[0]), [0, 0, 0], atol=1e-9) or np.isclose(np.degrees(ang[0, 2]), 360.0)
    _, ang, _ = navigation_angles(_poses(0.0), FRAME)
    assert np.isclose(np.degrees(ang[0, 2]), 90.0)
    # nose up (positive pitch about the imu y=left axis lowers the nose in FLU; FRD pitch up is positive)
    _, ang, _ = navigation_angles(_poses(0.0, pitch=-0.1), FRAME)
    assert np.isclose(ang[0, 1], 0.1)
    # right wing down: FLU roll about x positive lifts the left (y) side up -> right side down -> FRD roll positive
    _, ang, _ = navigation_angles(_poses(0.0, roll=0.05), FRAME)
    assert np.isclose(ang[0, 0], 0.05)


def test_meridian_convergence_corrects_heading_far_east() -> None:
    p = _poses(np.pi / 2)
    far = PoseSamples(p.t_ns, np.array([[1000.0, 0.0, 0.0]]), p.q)
    _, ang, gamma = navigation_angles(far, FRAME)
    # 1 km east at 48.1 N: convergence = dlon sin(lat)
    dlon = 1000.0 / (6378137.0 * np.cos(np.radians(48.1)) / np.sqrt(1 - 0.00669438 * np.sin(np.radians(48.1)) ** 2))
    assert np.isclose(gamma[0], dlon * np.sin(np.radians(48.1)), rtol=1e-3)
    heading = np.mod(ang[0, 2] + np.pi, 2 * np.pi) - np.pi
    assert np.isclose(heading, -gamma[0], atol=1e-9)


def test_gps_time_and_files(tmp_path) -> None:
    # 2017-01-01T00:00:00Z = Unix 1483228800 -> GPS 1167264018
    assert np.isclose(unix_ns_to_gps_seconds(np.array([1483228800 * 10**9]))[0], 1167264018.0)
    n = 50
    t = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 5_000_000
    yaw = np.linspace(0, 1, n)
    R = so3.euler_zyx_to_matrix(np.zeros(n), np.zeros(n), yaw)
    poses = PoseSamples(t, np.column_stack([np.linspace(0, 5, n), np.zeros(n), np.zeros(n)]), so3.matrix_to_quat(R))
    write_sbet(tmp_path / "t.sbet", poses, FRAME, velocity_map=np.tile([1.0, 0, 0], (n, 1)))
    rec = read_sbet(tmp_path / "t.sbet")
    assert rec.shape == (n, 17)
    lla = FRAME.enu_to_lla(poses.p)
    assert np.allclose(np.degrees(rec[:, 1]), lla[:, 0], atol=1e-12)
    assert np.allclose(rec[:, 5], 1.0, atol=1e-3)  # east velocity -> y (east) in NED
    write_geodetic_csv(tmp_path / "t.csv", poses, FRAME, sigma=np.full((n, 6), 0.01))
    table = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert table.shape == (n, 13)
    assert np.allclose(table[:, 2], lla[:, 1], atol=1e-9)
