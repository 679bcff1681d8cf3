"""The report of a run: the quality section (the steps' checks and what only the whole run shows),
the one-screen summary (report.json ``summary`` and the terminal), report.html's figures.

The HTML rendering is :mod:`kls_fusion.pipeline.report`.
"""
from __future__ import annotations

import itertools
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from kls_fusion.io.output_folder import write_text_atomic
from kls_fusion.pipeline.run_state import Run
from kls_fusion.pipeline.trajectories import AdjustedTrajectory, StepTrajectory, gnss_fit, output_times

if TYPE_CHECKING:
    from kls_fusion.types import Check


def _adjustment_steps(run: Run) -> list[str]:
    """Step 3 and the last step-6 round this run has (in run order)."""
    steps = [s for s in run.trajectories if s == "gnss_imu"]
    joints = [s for s in run.trajectories if s == "joint" or s.startswith("joint.")]
    return steps + joints[-1:]


def step_agreement(run: Run, first: str, second: str) -> list[Check]:
    """Position and attitude of two steps' trajectories compared against their combined 1-sigma
    (at every 20th output time both cover; ``second`` is an adjusted trajectory)."""
    from kls_fusion.evaluation.quality import agreement_check, step_words
    from kls_fusion.geometry import so3

    a, b = run.trajectories[first], run.trajectories[second]
    if not isinstance(b, AdjustedTrajectory):
        return []
    (a0, a1), (b0, b1) = a.time_range_ns(), b.time_range_ns()
    t = output_times(run.cfg, b)
    t = t[(t >= max(a0, b0)) & (t <= min(a1, b1))][::20]
    sig_a, sig_b = a.sigma_at(t), b.sigma_at(t)
    if len(t) < 2 or sig_a is None or sig_b is None:
        return []
    (p_a, R_a), (p_b, R_b) = a.trajectory_at(t), b.trajectory_at(t)
    dth = so3.log(np.einsum("nij,nkj->nik", R_a, R_b))  # about the map axes
    sp = np.sqrt(sig_a[0] ** 2 + sig_b[0] ** 2)
    sa = np.sqrt(sig_a[1] ** 2 + sig_b[1] ** 2)
    name = f"agreement.{first}_{second}"
    words = step_words(first), step_words(second)
    checks = [agreement_check(f"{name}.position", *words, "positions", p_a - p_b, sp, scale=100.0, unit="cm"),
              agreement_check(f"{name}.attitude", *words, "attitudes (about E/N/U)", dth, sa, scale=180.0 / np.pi,
                              unit="deg")]
    return [c for c in checks if c is not None]


def assemble_quality(run: Run, final: StepTrajectory) -> dict[str, Any]:
    """The ``quality`` section (:func:`kls_fusion.evaluation.quality.verdict`): every ``"checks"``
    list the steps put into the report (step 2's filter statistics; steps 3 and 6: convergence,
    normalized residuals, calibration against the priors, observability, variance factors), and
    what only the run as a whole shows: the share of outliers the robust loss downweighted and the
    GNSS residuals against the reported covariances of steps 3 and 6, the agreement of steps 2, 3
    and 6, the GNSS hold-out (also into ``run.report["holdout"]``); with the run's key figures."""
    from kls_fusion.evaluation import quality as q

    checks: list[Check] = []
    steps = _adjustment_steps(run)
    huber = [g for g, loss in (("gnss", run.cfg.gnss.robust.loss), ("plane", run.cfg.lidar.adjustment.robust_loss))
             if loss == "huber"]
    for step in steps:
        checks += q.robust_loss_checks(step, run.report.get(step, {}).get("residuals"), huber=huber)
        fit = gnss_fit(run.epochs, run.trajectories[step])
        c = q.gnss_covariance_check(step, fit.residual, fit.cov)
        if c is not None:
            checks.append(c)
    chain = [s for s in ("kalman", *steps) if s in run.trajectories]
    for first, second in itertools.pairwise(chain):
        checks += step_agreement(run, first, second)
    figures: dict[str, Any] = {}
    held = run.holdout
    if held is not None and len(held):
        from kls_fusion.evaluation.holdout import holdout_checks, holdout_report

        rep = holdout_report(held, {s: run.trajectories[s].antenna_at(held.t_ns) for s in chain})
        run.report["holdout"] = rep
        if chain:
            checks += holdout_checks(rep, chain[-1])
            r = rep["steps"][chain[-1]]
            if r.get("3d_m") is not None:
                floor = rep["fix_sigma_m"]
                figures["GNSS hold-out RMSE 3D"] = (
                    f"{100 * r['3d_m']:.1f} cm at {r['n']} held-out fixes (cubic interpolation of the kept fixes "
                    f"{100 * rep['interpolation']['3d_m']:.1f} cm, ratio {r['ratio_3d']:.2f}; the fixes' reported "
                    f"1-sigma h / v {100 * floor['horizontal_m']:.1f} / {100 * floor['vertical_m']:.1f} cm)")
    if isinstance(final, AdjustedTrajectory):
        from kls_fusion.pipeline.vehicle_frame import vehicle_frame

        run.report["vehicle_frame"], vehicle_checks = vehicle_frame(run, final)
        checks += vehicle_checks
        r = gnss_fit(run.epochs, final).residual
        if len(r):
            rms = 100 * np.sqrt(np.mean(r * r, axis=0))
            figures["GNSS residual RMS E/N/U"] = f"{rms[0]:.1f} / {rms[1]:.1f} / {rms[2]:.1f} cm ({len(r)} fixes)"
        sig = final.navigation_sigma(output_times(run.cfg, final)[::10], run.frame)
        if sig is not None and len(sig) and steps and steps[-1] != "gnss_imu":  # a scanner's final trajectory
            c = q.heading_sigma_check(steps[-1], sig[:, 8])
            if c is not None:
                checks.append(c)
        if sig is not None and len(sig):
            med = np.median(sig, axis=0)
            figures["trajectory 1-sigma median"] = (
                f"E/N/U {1e3 * med[0]:.1f} / {1e3 * med[1]:.1f} / {1e3 * med[2]:.1f} mm, roll / pitch / heading "
                f"{med[6]:.4f} / {med[7]:.4f} / {med[8]:.4f} deg")
    lidar = run.report.get("lidar", {})
    if "n_planes" in lidar:
        figures["planes"] = f"{lidar['n_planes']} planes from {run.report.get('features', {}).get('n_features')} features"
    return q.verdict(q.merge_checks(checks, q.collect_checks(run.report)), figures)


def write_report(run: Run, final: AdjustedTrajectory | None) -> None:
    """report.html with the figures of the run (and, with a final adjusted trajectory, the report's
    ``summary``); report.json is the driver's (written last)."""
    from kls_fusion.pipeline.report import Figures, render_html

    figs = Figures()
    t_ref = run.imu.t_ns[0]
    if final is not None:
        t = output_times(run.cfg, final)[::10]
        traj = final.poses(t).p
        sample = run.cloud_sample
        if sample is not None:
            figs.trajectory_topview(traj, sample[0], (sample[1] - t_ref) * 1e-9)
        else:
            figs.trajectory_topview(traj, None, None)
        from kls_fusion.pipeline.report_figures import add_run_figures, calibration_vs_prior

        add_run_figures(figs, run, final)  # GNSS fixes and residuals, sigma over time, step 3 - step 6
        run.report["calibration_vs_prior"] = calibration_vs_prior(run)
        t_s = (t - t_ref) * 1e-9
        calib = final.calibration()
        figs.series("Gyroscope bias", t_s, np.degrees(final.gyro_bias(t)) * 3600, ["x", "y", "z"], "deg/h")
        figs.series("Accelerometer bias", t_s, final.accel_bias(t) * 1e3, ["x", "y", "z"], "mm/s^2")
        kt = calib.get("bias_knot_times_s")
        if kt is not None and calib.get("gyro_bias_sigma") is not None:
            kt = np.asarray(kt) - (t_ref - final.t_ref_ns) * 1e-9
            figs.series("Gyroscope bias at knots with 1-sigma", kt, np.degrees(np.asarray(calib["gyro_bias"])) * 3600,
                        ["x", "y", "z"], "deg/h", sigma=np.degrees(np.asarray(calib["gyro_bias_sigma"])) * 3600)
        run.report["summary"] = final_summary(run, final)
    write_text_atomic(run.ws.out / "report.html", render_html(run.report, figs))


def final_summary(run: Run, final: AdjustedTrajectory) -> dict[str, Any]:
    """The one-screen summary: calibration with 1-sigma, residual RMS, counts, time."""
    rep = final.report()
    cal = rep["calibration"]
    out: dict[str, Any] = {
        "imu_delay_ms": _pm(cal.get("imu_delay_s"), cal.get("imu_delay_sigma_s"), 1e3),
        "gyro_scale_ppm": _pm(cal.get("gyro_scale_ppm"), cal.get("gyro_scale_sigma_ppm")),
        "accel_scale_ppm": _pm(cal.get("accel_scale_ppm"), cal.get("accel_scale_sigma_ppm")),
        "l_gnss_mm": _pm(cal.get("l_gnss_m"), cal.get("l_gnss_sigma_m"), 1e3),
    }
    for key in ("l_scanner_m", "boresight_deg"):
        if key in cal:
            scale = 1e3 if key.endswith("_m") else 1.0
            out[key.replace("_m", "_mm") if scale == 1e3 else key] = _pm(cal[key], cal.get(key.replace("_m", "_sigma_m").replace("_deg", "_sigma_deg")), scale)
    if cal.get("position_sigma_m") is not None:
        med_p = np.median(np.asarray(cal["position_sigma_m"]), axis=0) * 1e3
        med_a = np.median(np.asarray(cal["attitude_sigma_deg_about_map_enu"]), axis=0)
        out["trajectory_sigma_median"] = (f"E/N/U {med_p[0]:.1f} / {med_p[1]:.1f} / {med_p[2]:.1f} mm, about "
                                          f"E/N/U {med_a[0]:.4f} / {med_a[1]:.4f} / {med_a[2]:.4f} deg")
    for sensor, st in rep.get("residuals", {}).items():
        if sensor in ("gyro", "accel", "gnss", "plane") and isinstance(st, dict) and "rms" in st:
            rms = ", ".join(f"{x:.3f}" for x in np.atleast_1d(np.asarray(st["rms"], dtype=float)))
            out[f"normalized_residual_rms_{sensor}"] = rms
    feats = run.report.get("features", {})
    if feats:
        out["plane_features"] = feats.get("n_features")
    lidar = run.report.get("lidar", {})
    for k in ("n_planes", "n_correspondences", "n_rejected"):
        if k in lidar:
            out[k] = lidar[k]
    return out


def _pm(value: object, sigma: object, scale: float = 1.0) -> str:
    """'v +- s' text (element-wise for vectors)."""
    if value is None:
        return "n/a"
    v = np.atleast_1d(np.asarray(value, dtype=float)) * scale
    s = None if sigma is None else np.atleast_1d(np.asarray(sigma, dtype=float)) * scale
    if s is None:
        return ", ".join(f"{x:.3f} (fixed)" for x in v)
    return ", ".join(f"{x:.3f} +- {e:.3f}" for x, e in zip(v, s))


def print_summary(report: dict[str, Any], out: Path) -> None:
    """The one-screen summary at the end of a run."""
    lines = ["", "kls-fusion process summary", "-" * 60]
    if report.get("software"):
        lines.append(f"  {'software':<28} {report['software']}")
    for k, v in report.get("summary", {}).items():
        lines.append(f"  {k:<28} {v}")
    lines.append(f"  {'timings (s)':<28} " + ", ".join(f"{k} {v:.1f}" for k, v in report.get("timings_s", {}).items()))
    mem = report.get("memory_mb", {})
    if mem:
        evaluation = f", with the evaluation {mem['peak_with_evaluation']:.0f}" if "peak_with_evaluation" in mem else ""
        lines.append(f"  {'peak memory (MB)':<28} {mem['peak']:.0f} (largest worker {mem['peak_workers']:.0f}){evaluation}")
    for w in report.get("warnings", [])[:10]:
        lines.append(f"  warning: {w}")
    for n in report.get("notes", []):
        lines.append(f"  note: {n}")
    if "quality" in report:
        from kls_fusion.evaluation.quality import format_verdict

        lines.append("-" * 60)
        lines += ["  " + line for line in format_verdict(report["quality"]).splitlines()]
    lines.append(f"  results in {out} (report.html, report.json)")
    print("\n".join(lines), file=sys.stderr)
