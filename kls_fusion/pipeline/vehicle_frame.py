"""The vehicle's frame from the final trajectory: constraint point, encoder zero and mount pitch.

The adjusted imu trajectory and the encoder give the base frame's motion
(:class:`kls_fusion.geometry.head.HeadModel`, with the configured encoder offset and ``l_base_imu`` and the
axis tilt fitted to the trajectory where observable, :func:`~kls_fusion.pipeline.platform_frame.tilt_estimate`,
reported under ``axis_tilt``);
:func:`kls_fusion.estimation.calibration.vehicle_point.fit_vehicle_point` finds where on the vehicle
the non-holonomic constraint holds (``live.nhc.point_base``) and how far the base frame is turned
(yaw: the correction of ``extrinsics.encoder_offset_deg``) and pitched against the direction of
travel.  The encoder offset's 1-sigma includes the trajectory's heading 1-sigma (median over the run: the
base turns with the trajectory's heading error).  Reported under ``vehicle_frame`` in report.json; with ``live.nhc.enabled`` a configured
point the drive contradicts is a warning naming the better value.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from kls_fusion.types import Check

if TYPE_CHECKING:
    from kls_fusion.pipeline.run_state import Run
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory

SAMPLE_HZ = 50.0
MIN_FAST_S = 20.0  # seconds above the minimum speed needed for a fit


def vehicle_frame(run: Run, final: AdjustedTrajectory) -> tuple[dict[str, Any], list[Check]]:
    """(report section, checks) of the vehicle frame fitted to ``final`` (module docstring)."""
    from kls_fusion.estimation.calibration.vehicle_point import check_vehicle_point, constraint_rows, fit_vehicle_point
    from kls_fusion.geometry import so3
    from kls_fusion.geometry.head import HeadModel, head_model
    from kls_fusion.pipeline.platform_frame import encoder_at, tilt_estimate

    cfg = run.cfg
    t0, t1 = final.time_range_ns()
    t = np.arange(t0, t1, int(1e9 / SAMPLE_HZ), dtype=np.int64)
    if len(t) < 10:
        return {"fitted": False, "reason": "trajectory too short"}, []
    p, R = final.trajectory_at(t)
    v = final.velocity(t)
    w_imu = final.angular_velocity(t)
    head = head_model(cfg.extrinsics)
    frames = run.data.frame_angles
    tilt_rep: dict[str, Any] = {"fitted": False, "reason": "no encoder"}
    if frames is not None and len(frames) > 1:
        head, tilt_rep = tilt_estimate(final, cfg, frames)  # the fitted tilt where observable
        enc, enc_rate = encoder_at(frames, t)
    else:
        enc, enc_rate = np.zeros(len(t)), np.zeros(len(t))
        head = HeadModel(tilt=head.tilt, encoder_offset=0.0, l_base_imu=head.l_base_imu)  # no head: base = imu axes
    R_map_base, _ = head.base_from_imu(R, p, enc)
    v_base = v - np.einsum("nij,nj->ni", R, np.cross(w_imu, head.l_base_imu))
    w_base = head.base_rate(w_imu, enc_rate, enc)
    min_speed = max(float(cfg.live.nhc.min_speed_mps), 2.0)
    fast = np.linalg.norm(v, axis=1) >= min_speed
    if fast.sum() < MIN_FAST_S * SAMPLE_HZ:
        return {"fitted": False, "reason": f"less than {MIN_FAST_S:.0f} s above {min_speed:.1f} m/s"}, []
    fit = fit_vehicle_point(R_map_base, v_base, w_base, min_speed=min_speed, misalignment=True)
    C = so3.exp(np.array([0.0, 0.0, -fit.yaw])) @ so3.exp(np.array([0.0, fit.pitch, 0.0]))  # the fitted frame
    rows = constraint_rows(R_map_base @ C, v_base, w_base @ C, min_speed=min_speed)
    # the trajectory's own heading error turns the base with it: its median 1-sigma (about map up) adds
    sig = final.sigma_at(t[::10])
    heading_sigma = float(np.median(sig[1][:, 2])) if sig is not None and len(sig[1]) else 0.0
    offset_sigma = float(np.hypot(fit.yaw_sigma, heading_sigma))
    rep: dict[str, Any] = {
        "fitted": True, "samples": fit.n, "min_speed_mps": min_speed,
        "constraint_point_base_m": [float(x) if np.isfinite(s) else None for x, s in zip(fit.point, fit.sigma)],
        "constraint_point_sigma_m": [float(s) if np.isfinite(s) else None for s in fit.sigma],
        "encoder_offset_correction_deg": float(np.degrees(fit.yaw)) if np.isfinite(fit.yaw_sigma) else None,
        "encoder_offset_correction_sigma_deg": float(np.degrees(offset_sigma)) if np.isfinite(fit.yaw_sigma) else None,
        "encoder_offset_fit_sigma_deg": float(np.degrees(fit.yaw_sigma)) if np.isfinite(fit.yaw_sigma) else None,
        "trajectory_heading_sigma_deg": float(np.degrees(heading_sigma)),
        "encoder_offset_deg_estimate": (float(cfg.extrinsics.encoder_offset_deg + np.degrees(fit.yaw))
                                        if np.isfinite(fit.yaw_sigma) else None),
        "mount_pitch_deg": float(np.degrees(fit.pitch)) if np.isfinite(fit.pitch_sigma) else None,
        "mount_pitch_sigma_deg": float(np.degrees(fit.pitch_sigma)) if np.isfinite(fit.pitch_sigma) else None,
        "lateral_vertical_velocity_rms_mps": fit.rms,
        "axis_tilt": tilt_rep,
    }
    checks: list[Check] = []
    if cfg.live.nhc.enabled:
        checks.append(check_vehicle_point(np.asarray(cfg.live.nhc.point_base, dtype=float), fit, rows))
    return rep, checks
