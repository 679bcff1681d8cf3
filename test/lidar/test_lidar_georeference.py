"""Georeferencing (eq. 2.6): exactness, interpolation error against the continuous truth, inverse."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from kls_fusion.config import Config, replace
from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import CHUNK, PoseInterpolator
from kls_fusion.lidar.georeference import ScannerMount, georeference, georeference_vectors, to_scanner, vectors_to_scanner
from kls_fusion.sim import lidar_synth as ls
from kls_fusion.types import PoseSamples


def _direct(R: np.ndarray, p: np.ndarray, x: np.ndarray, mount: ScannerMount) -> np.ndarray:
    return np.einsum("nij,nj->ni", R, x @ mount.M_imu_scanner.T + mount.l_imu_scanner) + p


def _points(rng: np.random.Generator, n: int, t_lo: int, t_hi: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.sort(rng.integers(t_lo, t_hi, n)).astype(np.int64)
    x = rng.normal(size=(n, 3)) * 30.0
    return t, x


def test_exact_at_grid_samples_and_equal_to_slerp_between() -> None:
    motion = ls.Motion()
    grid = motion.samples(0.0, 2.0, 1000.0)
    traj = PoseInterpolator(grid)
    rng = np.random.default_rng(1)
    # at the samples themselves: exactly the sample pose
    k = rng.integers(0, len(grid), 500)
    x = rng.normal(size=(500, 3)) * 40.0
    R_k = so3.quat_to_matrix(grid.q[k])
    got = georeference(grid.t_ns[k], x, traj, ls.MOUNT)
    np.testing.assert_allclose(got, _direct(R_k, grid.p[k], x, ls.MOUNT), atol=1e-11, rtol=0)
    # between samples: the fast form equals the textbook slerp (quat_slerp) to double precision
    t, x = _points(rng, 5000, int(grid.t_ns[0]), int(grid.t_ns[-1]))
    i = np.searchsorted(grid.t_ns, t, side="right") - 1
    i = np.minimum(i, len(grid) - 2)
    s = (t - grid.t_ns[i]) / (grid.t_ns[i + 1] - grid.t_ns[i])
    R = so3.quat_to_matrix(so3.quat_slerp(grid.q[i], grid.q[i + 1], s))
    p = grid.p[i] + s[:, None] * (grid.p[i + 1] - grid.p[i])
    np.testing.assert_allclose(georeference(t, x, traj, ls.MOUNT), _direct(R, p, x, ls.MOUNT), atol=1e-10, rtol=0)
    R2, p2 = traj.pose_at(t)
    np.testing.assert_allclose(R2, R, atol=1e-13)
    np.testing.assert_allclose(p2, p, atol=1e-12)


def test_interpolation_error_against_continuous_trajectory_is_quantified() -> None:
    """1 kHz grid, 2.6 rad/s with a reversal-like angular acceleration of 5 rad/s^2.

    Slerp/linear interpolation deviates from the true curve by about alpha dt^2 / 8
    (6.5e-7 rad) and a dt^2 / 8 in position; at 50 m range that is 0.03 mm.
    """
    motion = ls.Motion(w=2.6, a=-5.0)
    grid = motion.samples(0.0, 1.0, 1000.0)
    traj = PoseInterpolator(grid)
    rng = np.random.default_rng(2)
    t = np.sort(rng.integers(grid.t_ns[0], grid.t_ns[-1], 20000)).astype(np.int64)
    R_true, p_true = motion.pose((t - ls.T0_NS) * 1e-9)
    R, p = traj.pose_at(t)
    rot_err = np.linalg.norm(so3.log(np.swapaxes(R_true, 1, 2) @ R), axis=1)
    pos_err = np.linalg.norm(p - p_true, axis=1)
    dt = 1e-3
    bound_rot = 5.2 * dt**2 / 8.0 * 1.5  # |alpha| <= 5 rad/s^2 plus the small wobble terms, 50 % margin
    assert rot_err.max() < bound_rot
    assert rot_err.max() > 0.2 * bound_rot  # the bound is tight: the error is really of that order
    assert pos_err.max() < 1e-7  # accelerations below 0.1 m/s^2 here
    x = np.tile([50.0, 0.0, 0.0], (t.shape[0], 1))
    err_pt = np.linalg.norm(georeference(t, x, traj, ls.MOUNT) - _direct(R_true, p_true, x, ls.MOUNT), axis=1)
    assert err_pt.max() < 5e-5  # m at 50 m


def test_inverse_and_vectors_round_trip() -> None:
    traj = PoseInterpolator(ls.Motion().samples(0.0, 1.0, 500.0))
    rng = np.random.default_rng(3)
    t, x = _points(rng, 3 * CHUNK + 17, int(traj.t0_ns), int(traj.t_end_ns))
    xm = georeference(t, x, traj, ls.MOUNT)
    np.testing.assert_allclose(to_scanner(t, xm, traj, ls.MOUNT), x, atol=1e-9)
    c, n = x[:100], x[:100] / np.linalg.norm(x[:100], axis=1, keepdims=True)
    cm, nm = georeference_vectors(t[:100], c, n, traj, ls.MOUNT)
    np.testing.assert_allclose(cm, xm[:100], atol=1e-10)
    c2, n2 = vectors_to_scanner(t[:100], cm, nm, traj, ls.MOUNT)
    np.testing.assert_allclose(c2, c, atol=1e-9)
    np.testing.assert_allclose(n2, n, atol=1e-12)


def test_threads_non_uniform_grid_and_coarse_grid_agree() -> None:
    motion = ls.Motion()
    grid = motion.samples(0.0, 1.0, 1000.0)
    rng = np.random.default_rng(4)
    t, x = _points(rng, 4 * CHUNK + 5, int(grid.t_ns[0]), int(grid.t_ns[-1]))
    ref = georeference(t, x, PoseInterpolator(grid, workers=1), ls.MOUNT)
    np.testing.assert_array_equal(georeference(t, x, PoseInterpolator(grid, workers=2), ls.MOUNT), ref)
    # non-uniform grid (searchsorted path): drop every third sample except the ends
    keep = np.ones(len(grid), bool)
    keep[1:-1:3] = False
    sparse = grid.select(keep)
    tr = PoseInterpolator(sparse)
    R, p = tr.pose_at(t)
    np.testing.assert_allclose(georeference(t, x, tr, ls.MOUNT), _direct(R, p, x, ls.MOUNT), atol=1e-10)
    # a 20 Hz grid (0.13 rad per interval) takes the closed form, still slerp
    coarse = PoseInterpolator(motion.samples(0.0, 1.0, 20.0))
    assert coarse.max_interval_angle > 0.02
    Rc, pc = coarse.pose_at(t)
    np.testing.assert_allclose(georeference(t, x, coarse, ls.MOUNT), _direct(Rc, pc, x, ls.MOUNT), atol=1e-10)


def test_out_of_range_policies() -> None:
    grid = ls.Motion().samples(0.0, 1.0, 100.0)
    t = np.array([grid.t_ns[0] - 5_000_000, grid.t_ns[0] + 1000, grid.t_ns[-1] + 5_000_000], dtype=np.int64)
    x = np.ones((3, 3))
    with pytest.raises(DataError, match="outside the trajectory"):
        georeference(t, x, PoseInterpolator(grid), ScannerMount.identity())
    out = georeference(t, x, PoseInterpolator(grid, out_of_range="nan"), ScannerMount.identity())
    assert np.isnan(out[[0, 2]]).all() and np.isfinite(out[1]).all()
    clamp = georeference(t, x, PoseInterpolator(grid, out_of_range="clamp"), ScannerMount.identity())
    R0 = so3.quat_to_matrix(grid.q[0])
    np.testing.assert_allclose(clamp[0], R0 @ x[0] + grid.p[0], atol=1e-12)
    tol = georeference(t[[0]], x[[0]], PoseInterpolator(grid, tolerance_ns=10_000_000), ScannerMount.identity())
    np.testing.assert_allclose(tol[0], clamp[0], atol=1e-12)
    with pytest.raises(DataError, match="int64"):
        PoseInterpolator(grid).locate(t.astype(float))


def test_bad_trajectories_are_refused() -> None:
    grid = ls.Motion().samples(0.0, 1.0, 100.0)
    with pytest.raises(DataError, match="at least 2"):
        PoseInterpolator(grid.select(np.array([0])))
    t = grid.t_ns.copy()
    t[5] = t[4]
    with pytest.raises(DataError, match="strictly increasing"):
        PoseInterpolator(PoseSamples(t, grid.p, grid.q))
    q = grid.q.copy()
    q[7] *= 1.1
    with pytest.raises(DataError, match="not unit"):
        PoseInterpolator(PoseSamples(grid.t_ns, grid.p, q))


def test_mount_from_config() -> None:
    cfg = replace(Config(), extrinsics={"boresight_rpy_deg": [1.0, -2.0, 3.0], "l_scanner": [0.1, 0.2, 0.3]})
    mount = ScannerMount.from_config(cfg)
    R = so3.euler_zyx_to_matrix(*np.deg2rad([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(mount.M_imu_scanner, R)
    x = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(mount.scanner_to_imu(x), x @ R.T + [0.1, 0.2, 0.3])
    np.testing.assert_allclose(mount.imu_to_scanner(mount.scanner_to_imu(x)), x, atol=1e-14)


def test_lidar_core_imports_without_rclpy() -> None:
    code = (
        "import sys; sys.modules['rclpy'] = None; "
        "import kls_fusion.lidar.georeference, kls_fusion.lidar.segments, kls_fusion.lidar.features, "
        "kls_fusion.lidar.correspondences, kls_fusion.lidar.degeneracy, kls_fusion.estimation.residuals.plane_residuals"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(__import__("pathlib").Path(__file__).parents[2]))
