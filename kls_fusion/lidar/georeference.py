"""Georeferencing (MATH.md "Planes", eq. 2.6): every point through the trajectory at its own time.

    x_map = R_map_imu(t) (M_imu_scanner x_scanner + l_imu_scanner) + p_map_imu(t)

The trajectory arrives as a dense :class:`~kls_fusion.types.PoseSamples` grid, interpolated per
point by :class:`~kls_fusion.geometry.pose_interpolation.PoseInterpolator` (slerp to double
precision).  What remains is the interpolation error of slerp/linear against the continuous trajectory,
about ``|angular acceleration| dt^2 / 8`` and ``|acceleration| dt^2 / 8`` (quantified in
``test/lidar/test_lidar_georeference.py``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.errors import ConfigError
from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator

if TYPE_CHECKING:
    from kls_fusion.config import Config, ExtrinsicsConfig


@dataclass(frozen=True)
class ScannerMount:
    """Scanner mounting on the imu frame: ``x_imu = M_imu_scanner x_scanner + l_imu_scanner``.

    M_imu_scanner: (3, 3) rotation scanner -> imu (boresight); l_imu_scanner: (3,) m, imu axes.
    """

    M_imu_scanner: np.ndarray
    l_imu_scanner: np.ndarray

    def __post_init__(self) -> None:
        M = np.asarray(self.M_imu_scanner, dtype=float)
        lever = np.asarray(self.l_imu_scanner, dtype=float)
        if M.shape != (3, 3) or lever.shape != (3,):
            raise ConfigError(
                f"scanner mount: M_imu_scanner must be 3x3 and l_imu_scanner 3 numbers, got {M.shape}, {lever.shape}"
            )
        if not np.allclose(M.T @ M, np.eye(3), atol=1e-9) or np.linalg.det(M) < 0:
            raise ConfigError("scanner mount: M_imu_scanner is not a rotation matrix")
        object.__setattr__(self, "M_imu_scanner", M)
        object.__setattr__(self, "l_imu_scanner", lever)

    @classmethod
    def identity(cls) -> ScannerMount:
        """Scanner frame = imu frame."""
        return cls(np.eye(3), np.zeros(3))

    @property
    def is_identity(self) -> bool:
        """True when M = I and l = 0 exactly."""
        return bool(np.array_equal(self.M_imu_scanner, np.eye(3)) and not self.l_imu_scanner.any())

    @classmethod
    def from_config(cls, cfg: Config | ExtrinsicsConfig) -> ScannerMount:
        """From ``extrinsics.scanner_axes`` A, ``boresight_rpy_deg`` (M = A Rz(yaw) Ry(pitch) Rx(roll)) and
        ``extrinsics.l_scanner``."""
        from kls_fusion.config import Config
        from kls_fusion.geometry.head import scanner_axes_matrix

        ext = cfg.extrinsics if isinstance(cfg, Config) else cfg
        roll, pitch, yaw = np.deg2rad(np.asarray(ext.boresight_rpy_deg, dtype=float))
        A = scanner_axes_matrix(ext.scanner_axes)
        return cls(A @ so3.euler_zyx_to_matrix(roll, pitch, yaw), np.asarray(ext.l_scanner, dtype=float))

    def perturbed(self, d_lever: np.ndarray | None = None, d_boresight: np.ndarray | None = None) -> ScannerMount:
        """``(M Exp(d_boresight), l + d_lever)``: the retraction the plane Jacobians use."""
        M = self.M_imu_scanner if d_boresight is None else self.M_imu_scanner @ so3.exp(d_boresight)
        lever = self.l_imu_scanner if d_lever is None else self.l_imu_scanner + d_lever
        return ScannerMount(M, lever)

    def scanner_to_imu(self, x_scanner: np.ndarray) -> np.ndarray:
        """(n, 3) scanner-frame points -> (n, 3) imu-frame points."""
        out: np.ndarray = np.asarray(x_scanner, dtype=float) @ self.M_imu_scanner.T + self.l_imu_scanner
        return out

    def imu_to_scanner(self, x_imu: np.ndarray) -> np.ndarray:
        """(n, 3) imu-frame points -> (n, 3) scanner-frame points."""
        out: np.ndarray = (np.asarray(x_imu, dtype=float) - self.l_imu_scanner) @ self.M_imu_scanner
        return out


def georeference(
    t_ns: np.ndarray, xyz_scanner: np.ndarray, trajectory: PoseInterpolator, mount: ScannerMount
) -> np.ndarray:
    """Eq. 2.6 per point: (n,) int64 ns, (n, 3) m scanner frame -> (n, 3) m map frame (float64).

    The result is column-major (a transposed (3, n) array, see :meth:`PoseInterpolator.imu_to_map`).
    """
    return trajectory.imu_to_map(t_ns, xyz_scanner, mount)


def to_scanner(t_ns: np.ndarray, xyz_map: np.ndarray, trajectory: PoseInterpolator, mount: ScannerMount) -> np.ndarray:
    """The inverse of :func:`georeference`: map-frame points at times t -> scanner frame (n, 3)."""
    return trajectory.map_to_imu(t_ns, xyz_map, mount)


def georeference_vectors(
    t_ns: np.ndarray,
    c_scanner: np.ndarray,
    n_scanner: np.ndarray,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
) -> tuple[np.ndarray, np.ndarray]:
    """Points and directions at times t: ``c~ = R (M c + l) + p`` and ``n~ = R M n`` ((m, 3) each)."""
    R, p = trajectory.pose_at(t_ns)
    c_imu = mount.scanner_to_imu(c_scanner)
    n_imu = np.asarray(n_scanner, dtype=float) @ mount.M_imu_scanner.T
    return np.einsum("nij,nj->ni", R, c_imu) + p, np.einsum("nij,nj->ni", R, n_imu)


def vectors_to_scanner(
    t_ns: np.ndarray,
    c_map: np.ndarray,
    n_map: np.ndarray,
    trajectory: PoseInterpolator,
    mount: ScannerMount,
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`georeference_vectors`: map-frame (c, n) at times t -> scanner frame."""
    R, p = trajectory.pose_at(t_ns)
    c_imu = np.einsum("nji,nj->ni", R, np.asarray(c_map, dtype=float) - p)
    n_imu = np.einsum("nji,nj->ni", R, np.asarray(n_map, dtype=float))
    return mount.imu_to_scanner(c_imu), n_imu @ mount.M_imu_scanner
