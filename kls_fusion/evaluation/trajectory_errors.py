"""Absolute trajectory errors of an estimate against a truth, both in the map frame (no alignment).

The truth is interpolated at the estimate's stamps (:func:`interpolate_poses`): positions
linearly, rotations along the geodesic between the bracketing truth samples.  Estimate stamps outside the truth's time span or in
a truth gap longer than ``max_gap_s`` are dropped (counted).

Errors (estimate minus truth):
* position: e = p_est - p_true (n, 3) in map E, N, U (m); 3D norm.
* orientation: roll, pitch, heading differences of the ZYX Euler angles of R_map_imu
  (R = Rz(heading) Ry(pitch) Rx(roll); heading here is the yaw angle measured from east,
  counter-clockwise), wrapped to (-180, 180] deg; and the total rotation angle
  |Log(R_true^T R_est)| in deg.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kls_fusion.errors import DataError
from kls_fusion.geometry import so3
from kls_fusion.geometry.pose_interpolation import PoseInterpolator
from kls_fusion.types import PoseSamples


@dataclass(frozen=True, eq=False)
class TrajectoryErrors:
    """Per-stamp errors and summary statistics.

    t_s (n,) s since the first evaluated stamp; t_ns (n,) int64 absolute stamps;
    position (n, 3) m (E, N, U); rpy_deg (n, 3) (roll, pitch, heading); angle_deg (n,);
    n_dropped: estimate stamps without truth; stats: see :meth:`summary`.
    """

    t_ns: np.ndarray
    t_s: np.ndarray
    position: np.ndarray
    rpy_deg: np.ndarray
    angle_deg: np.ndarray
    n_dropped: int

    @property
    def position_norm(self) -> np.ndarray:
        """(n,) 3D position error m."""
        return np.linalg.norm(self.position, axis=1)

    def summary(self) -> dict[str, Any]:
        """RMSE / max (and mean) of the 3D and per-axis position errors (m) and the angles (deg)."""

        def rms(x: np.ndarray) -> float:
            return float(np.sqrt(np.mean(np.square(x))))

        p3 = self.position_norm
        out: dict[str, Any] = {
            "n": int(len(self.t_ns)),
            "n_dropped": self.n_dropped,
            "duration_s": float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0,
            "position_3d": {"rmse": rms(p3), "max": float(p3.max()), "mean": float(p3.mean())},
        }
        for i, axis in enumerate(("east", "north", "up")):
            e = self.position[:, i]
            out[f"position_{axis}"] = {"rmse": rms(e), "max_abs": float(np.abs(e).max()), "mean": float(e.mean())}
        for i, name in enumerate(("roll", "pitch", "heading")):
            a = self.rpy_deg[:, i]
            out[f"{name}_deg"] = {"rmse": rms(a), "max_abs": float(np.abs(a).max()), "mean": float(a.mean())}
        out["angle_deg"] = {"rmse": rms(self.angle_deg), "max": float(self.angle_deg.max()),
                            "mean": float(self.angle_deg.mean())}  # fmt: skip
        return out


def interpolate_poses(truth: PoseSamples, t_ns: np.ndarray, *, max_gap_s: float = 1.0
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Truth at stamps t_ns (n,): positions (k, 3), quaternions xyzw (k, 4) and the mask (n,) of
    stamps that could be interpolated (inside the span, bracketing samples <= max_gap_s apart).

    The truth may be unsorted and repeat stamps (sorted, the first of equal stamps kept); the
    interpolation is :class:`~kls_fusion.geometry.pose_interpolation.PoseInterpolator`'s
    (linear position, geodesic rotation).  Nothing is extrapolated: stamps outside the truth's
    span or in a longer gap are left out of the result and marked False in the mask."""
    order = np.argsort(truth.t_ns, kind="stable")
    tt = np.asarray(truth.t_ns, dtype=np.int64)[order]
    keep = np.r_[True, np.diff(tt) > 0]  # drop duplicate stamps
    tt, p, q = tt[keep], truth.p[order][keep], so3.quat_normalize(truth.q[order][keep])
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(tt) < 2:
        raise DataError("truth trajectory needs at least two distinct stamps")
    j = np.clip(np.searchsorted(tt, t_ns, side="right") - 1, 0, len(tt) - 2)
    ok = (t_ns >= tt[0]) & (t_ns <= tt[-1]) & ((tt[j + 1] - tt[j]) * 1e-9 <= max_gap_s)
    R_i, p_i = PoseInterpolator(PoseSamples(t_ns=tt, p=p, q=q)).pose_at(t_ns[ok])
    return p_i, so3.matrix_to_quat(R_i), ok


def trajectory_errors(estimate: PoseSamples, truth: PoseSamples, *, max_gap_s: float = 1.0) -> TrajectoryErrors:
    """Errors of ``estimate`` against ``truth`` (both imu-in-map, same time base); DataError if
    the two do not overlap in time."""
    if len(estimate) == 0:
        raise DataError("estimated trajectory is empty")
    p_t, q_t, ok = interpolate_poses(truth, estimate.t_ns, max_gap_s=max_gap_s)
    if not ok.any():
        raise DataError(
            f"trajectory and truth do not overlap in time: estimate {estimate.t_ns.min() * 1e-9:.3f}.."
            f"{estimate.t_ns.max() * 1e-9:.3f} s, truth {truth.t_ns.min() * 1e-9:.3f}..{truth.t_ns.max() * 1e-9:.3f} s"
        )
    t_ns = estimate.t_ns[ok]
    p_e = estimate.p[ok]
    R_e = so3.quat_to_matrix(estimate.q[ok])
    R_t = so3.quat_to_matrix(q_t)
    dp = p_e - p_t
    e_rpy = np.stack(so3.matrix_to_euler_zyx(R_e), axis=1)
    t_rpy = np.stack(so3.matrix_to_euler_zyx(R_t), axis=1)
    d_rpy = np.degrees(np.angle(np.exp(1j * (e_rpy - t_rpy))))
    angle = np.degrees(np.linalg.norm(so3.log(np.swapaxes(R_t, -1, -2) @ R_e), axis=1))
    return TrajectoryErrors(
        t_ns=t_ns,
        t_s=(t_ns - t_ns[0]).astype(np.float64) * 1e-9,
        position=dp,
        rpy_deg=d_rpy,
        angle_deg=angle,
        n_dropped=int(np.count_nonzero(~ok)),
    )


def format_trajectory_table(errors: TrajectoryErrors) -> str:
    """Text summary: position RMSE/max (mm) 3D and per axis, angles RMSE/max (deg)."""
    s = errors.summary()
    lines = [f"Trajectory errors vs truth ({s['n']} poses, {s['duration_s']:.1f} s, {s['n_dropped']} without truth)",
             f"{'':<14}{'RMSE':>10}{'max':>10}"]  # fmt: skip
    lines.append(f"{'3D [mm]':<14}{s['position_3d']['rmse'] * 1e3:>10.1f}{s['position_3d']['max'] * 1e3:>10.1f}")
    for axis in ("east", "north", "up"):
        e = s[f"position_{axis}"]
        lines.append(f"{axis + ' [mm]':<14}{e['rmse'] * 1e3:>10.1f}{e['max_abs'] * 1e3:>10.1f}")
    for name in ("roll", "pitch", "heading"):
        a = s[f"{name}_deg"]
        lines.append(f"{name + ' [deg]':<14}{a['rmse']:>10.4f}{a['max_abs']:>10.4f}")
    lines.append(f"{'angle [deg]':<14}{s['angle_deg']['rmse']:>10.4f}{s['angle_deg']['max']:>10.4f}")
    return "\n".join(lines)


def sigma_consistency(estimate: PoseSamples, position_sigma: np.ndarray, attitude_sigma_deg: np.ndarray,
                      mean_attitude_sigma_deg: np.ndarray, truth: PoseSamples) -> dict[str, Any]:
    """How honest a trajectory's reported 1-sigma is against the truth.

    estimate: poses at the sigma times; position_sigma (n, 3) m (E, N, U); attitude_sigma_deg
    (n, 3) about map E, N, U; mean_attitude_sigma_deg (3,) the claimed 1-sigma of the run's mean
    rotation.  Returns RMS(error / sigma) per axis (1 = honest, < 1 conservative), the median
    sigmas, and the run's mean rotation error beside its claimed sigma (rotation errors about
    the map axes, Log(R_est R_true^T)).
    """
    p_t, q_t, ok = interpolate_poses(truth, estimate.t_ns)
    if not ok.any():
        raise DataError("sigma check: trajectory and truth do not overlap in time")
    dp = estimate.p[ok] - p_t
    dth = np.degrees(so3.log(so3.quat_to_matrix(estimate.q[ok]) @ np.swapaxes(so3.quat_to_matrix(q_t), 1, 2)))
    sp, sa = np.asarray(position_sigma)[ok], np.asarray(attitude_sigma_deg)[ok]
    return {
        "n": int(np.count_nonzero(ok)),
        "rms_normalized_position_enu": np.sqrt(np.mean(np.square(dp / sp), axis=0)).tolist(),
        "rms_normalized_attitude_enu": np.sqrt(np.mean(np.square(dth / sa), axis=0)).tolist(),
        "median_sigma_position_m": np.median(sp, axis=0).tolist(),
        "median_sigma_attitude_deg": np.median(sa, axis=0).tolist(),
        "mean_rotation_error_deg": dth.mean(axis=0).tolist(),
        "mean_attitude_sigma_deg": np.asarray(mean_attitude_sigma_deg, dtype=float).tolist(),
    }
