"""The trajectory outputs of ``base_link``, the non-rotating platform frame (``frame.trajectory_frame``).

``base_link`` follows from the adjusted imu trajectory through the head model
(:class:`kls_fusion.geometry.head.HeadModel`, the ``extrinsics`` keys): ``R_map_base = R_map_imu
R_base_imu^T`` with ``R_base_imu = Rz(encoder_sense * encoder + encoder_offset) R_head_imu(axis_tilt)``
and ``p_map_base = p_map_imu - R_map_imu l_base_imu``.  Without an encoder (a platform without a
rotating head) the encoder reads 0: ``base_link`` is the imu composed with the fixed mount
``Rz(encoder_offset) R_head_imu`` and ``l_base_imu``.

Velocity of the base_link origin ``v = v_imu - R_map_imu (omega_imu x l_base_imu)`` (map); angular
rate ``omega_base = R_base_imu omega_imu - sense * encoder_rate e_z`` (base axes); acceleration the
imu's minus the central difference (+-5 ms) of the lever term.  Position samples about the solution
(1-sigma) move by ``-dtheta x R_map_imu l_base_imu``; roll / pitch / heading sigma are taken about the
base_link axes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.geometry import so3
from kls_fusion.geometry.head import HeadModel, PlatformSamples, encoder_readings, head_model, platform_samples
from kls_fusion.types import PoseSamples

if TYPE_CHECKING:
    from kls_fusion.config import Config
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory
    from kls_fusion.types import FrameAngles

_H_NS = 5_000_000  # half step of the lever term's central difference


@dataclass(frozen=True)
class TrajectoryFiles:
    """What the TUM, CSV, SBET and SMRMSG writers take for one frame (imu or base_link): poses,
    velocity (n, 3) map m/s, rate and acceleration (n, 3) in the frame's axes, sigma (n, 9) or None."""

    poses: PoseSamples
    velocity_map: np.ndarray
    rate_body: np.ndarray
    accel_body: np.ndarray
    sigma: np.ndarray | None


def encoder_at(frame_angles: FrameAngles | None, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(reading rad, rate rad/s) of the encoder at ``t_ns`` (:func:`~kls_fusion.geometry.head.encoder_readings`);
    zeros without an encoder (fewer than two readings)."""
    t_q = np.asarray(t_ns, dtype=np.int64)
    if frame_angles is None or len(frame_angles) < 2:
        return np.zeros(t_q.shape[0]), np.zeros(t_q.shape[0])
    return encoder_readings(frame_angles.t_ns, frame_angles.angle, t_q)


def base_link_poses(s: PlatformSamples) -> PoseSamples:
    """The base_link poses of platform samples."""
    return PoseSamples(s.t_ns, s.p_map_base, so3.matrix_to_quat(s.R_map_base), child="base_link")


TILT_SAMPLE_NS = 20_000_000  # 50 Hz samples of the trajectory for the tilt fit


def tilt_estimate(traj: AdjustedTrajectory, cfg: Config,
                  frame_angles: FrameAngles | None) -> tuple[HeadModel, dict[str, object]]:
    """(head model for the outputs, report) of the axis tilt fitted to the trajectory
    (:func:`~kls_fusion.estimation.calibration.head_fit.fit_axis_tilt`): the fit combined with the prior
    ``extrinsics.axis_tilt_deg`` +- ``axis_tilt_sigma_deg``; observable by the rule of
    :func:`~kls_fusion.estimation.precision.observability.screen` (``solver.observable_max_sigma_ratio``).
    The head model takes the combined tilt when ``extrinsics.estimate_axis_tilt`` and observable."""
    from kls_fusion.estimation.calibration.head_fit import fit_axis_tilt
    from kls_fusion.estimation.precision.observability import CalibrationPrior, screen

    head = head_model(cfg.extrinsics)
    if frame_angles is None or len(frame_angles) < 2:
        return head, {"fitted": False, "reason": "no encoder"}
    t0, t1 = traj.time_range_ns()
    t = np.arange(t0, t1, TILT_SAMPLE_NS, dtype=np.int64)
    enc, rate = encoder_at(frame_angles, t)
    fit = fit_axis_tilt(head, (t - t0) * 1e-9, traj.angular_velocity(t), enc, rate)
    if not fit.fitted:
        return head, {"fitted": False, "reason": fit.reason}
    prior = np.full(2, np.radians(cfg.extrinsics.axis_tilt_sigma_deg))
    info = 1.0 / prior**2 + 1.0 / fit.sigma**2
    post_sigma = 1.0 / np.sqrt(info)
    correction = fit.correction / fit.sigma**2 / info
    rows = screen([CalibrationPrior("axis_tilt", "axis_tilt", np.arange(2), np.zeros(2), prior)],
                  np.diag(post_sigma**2), float(cfg.solver.observable_max_sigma_ratio))
    observable = all(bool(r["observable"]) for r in rows)
    tilt = head.tilt + correction
    rep: dict[str, object] = {
        "fitted": True, "samples": fit.n, "observable": observable,
        "axis_tilt_deg": np.degrees(tilt).tolist(), "axis_tilt_sigma_deg": np.degrees(post_sigma).tolist(),
        "fit_correction_deg": np.degrees(fit.correction).tolist(), "fit_sigma_deg": np.degrees(fit.sigma).tolist(),
        "used_by_outputs": bool(cfg.extrinsics.estimate_axis_tilt and observable),
    }
    if not observable:
        rep["reason"] = "not observable from this run"
    if rep["used_by_outputs"]:
        head = HeadModel(tilt=tilt, encoder_offset=head.encoder_offset, encoder_sense=head.encoder_sense,
                         l_base_imu=head.l_base_imu)
    return head, rep


def trajectory_platform(traj: AdjustedTrajectory, t_ns: np.ndarray, head: HeadModel,
                        frame_angles: FrameAngles | None) -> PlatformSamples:
    """base_link of an adjusted trajectory at t_ns (inside its time range)."""
    t = np.asarray(t_ns, dtype=np.int64)
    p, R = traj.trajectory_at(t)
    enc, rate = encoder_at(frame_angles, t)
    return platform_samples(head, t, p, R, traj.velocity(t), traj.angular_velocity(t), enc, rate)


def platform_acceleration(traj: AdjustedTrajectory, samples: PlatformSamples, head: HeadModel,
                          frame_angles: FrameAngles | None) -> np.ndarray:
    """(n, 3) acceleration of the base_link origin in map, m/s^2: the imu's minus the central
    difference of the lever terms (exact without lever arms)."""
    t = samples.t_ns
    a = traj.acceleration(t)
    if not (np.any(head.l_base_imu) or np.any(head.t_base_link_base)):
        return a
    t0, t1 = traj.time_range_ns()
    lo, hi = np.clip(t - _H_NS, t0, t1), np.clip(t + _H_NS, t0, t1)

    def lever_velocity(tq: np.ndarray) -> np.ndarray:
        s = trajectory_platform(traj, tq, head, frame_angles)
        out: np.ndarray = traj.velocity(tq) - s.v_map
        return out

    dt = np.maximum(hi - lo, 1) * 1e-9
    return a - (lever_velocity(hi) - lever_velocity(lo)) / dt[:, None]


def platform_sigma(traj: AdjustedTrajectory, t_ns: np.ndarray, frame: LocalFrame, head: HeadModel,
                   frame_angles: FrameAngles | None) -> np.ndarray | None:
    """(n, 9) navigation 1-sigma of base_link at t_ns (:func:`~kls_fusion.io.trajectory_formats.navigation_sigma`
    of the posterior samples moved to base_link); None without samples."""
    from kls_fusion.io.trajectory_formats import navigation_sigma

    spread = traj.pose_spread
    if spread is None:
        return None
    s = trajectory_platform(traj, spread.t_ns, head, frame_angles)
    _, R = traj.trajectory_at(spread.t_ns)
    lever_map = np.einsum("nij,j->ni", R, head.l_base_imu)
    dp = spread.dp - np.cross(spread.dtheta, lever_map[None])
    sig = navigation_sigma(base_link_poses(s), dp, spread.dv, spread.dtheta, frame)
    tq, ts = (np.asarray(t_ns) - spread.t_ns[0]) * 1e-9, (spread.t_ns - spread.t_ns[0]) * 1e-9
    return np.stack([np.interp(tq, ts, sig[:, j]) for j in range(sig.shape[1])], axis=1)


def platform_outputs(traj: AdjustedTrajectory, t_ns: np.ndarray, frame: LocalFrame, cfg: Config,
                     frame_angles: FrameAngles | None) -> TrajectoryFiles:
    """The trajectory files' samples of base_link at t_ns."""
    head, _ = tilt_estimate(traj, cfg, frame_angles)
    s = trajectory_platform(traj, t_ns, head, frame_angles)
    accel_map = platform_acceleration(traj, s, head, frame_angles)
    return TrajectoryFiles(base_link_poses(s), s.v_map, s.omega_base, np.einsum("nji,nj->ni", s.R_map_base, accel_map),
                           platform_sigma(traj, t_ns, frame, head, frame_angles))
