"""Geodetic CSV and SBET: navigation angles of known attitudes, GPS time, round trip."""
from __future__ import annotations

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.local_frame import LocalFrame
from kls_fusion.io.gps_time import unix_ns_to_gps_seconds
from kls_fusion.io.trajectory_formats import (
    navigation_angles,
    navigation_sigma,
    read_sbet,
    read_smrmsg,
    write_geodetic_csv,
    write_sbet,
    write_smrmsg,
)
from kls_fusion.types import PoseSamples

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


def test_navigation_sigma_follows_the_angle_conventions(tmp_path) -> None:
    # a level imu with its x axis 30 deg north of east; samples: rotations about map up (heading)
    # and about the imu's own x axis (roll), of known RMS, and positions of known RMS
    rng = np.random.default_rng(4)
    k, yaw = 4000, np.radians(30.0)
    poses = _poses(yaw)
    x_axis = so3.quat_to_matrix(poses.q)[0] @ np.array([1.0, 0.0, 0.0])
    a_up, a_roll = rng.normal(0, 2e-4, k), rng.normal(0, 5e-5, k)
    dtheta = (a_up[:, None] * np.array([0.0, 0.0, 1.0]) + a_roll[:, None] * x_axis)[:, None, :]
    dp = rng.normal(0, [0.01, 0.02, 0.03], (k, 1, 3))
    dv = rng.normal(0, 0.001, (k, 1, 3))
    sig = navigation_sigma(poses, dp, dv, dtheta, FRAME)
    rms = lambda x: np.sqrt(np.mean(np.square(x), axis=0))  # noqa: E731
    assert np.allclose(sig[0, :3], rms(dp[:, 0]), rtol=1e-12)
    assert np.allclose(sig[0, 3:6], rms(dv[:, 0]), rtol=1e-12)
    assert np.isclose(sig[0, 8], np.degrees(rms(a_up)), rtol=1e-3)  # heading (NED, clockwise: same size)
    assert np.isclose(sig[0, 6], np.degrees(rms(a_roll)), rtol=1e-3)  # roll about the body x axis
    assert sig[0, 7] < 1e-3 * sig[0, 8]  # no pitch
    # the SBET companion: N, E, D order, angles in arc-minutes, GPS seconds of week
    t = poses.t_ns
    write_smrmsg(tmp_path / "s.out", t, sig)
    rec = read_smrmsg(tmp_path / "s.out")
    assert rec.shape == (1, 10)
    assert np.isclose(rec[0, 0], np.mod(unix_ns_to_gps_seconds(t)[0], 604800.0))
    assert np.allclose(rec[0, 1:4], sig[0, [1, 0, 2]]) and np.allclose(rec[0, 4:7], sig[0, [4, 3, 5]])
    assert np.allclose(rec[0, 7:10], sig[0, 6:9] * 60.0)
