"""The report's figures of a run's precision and of its steps' agreement, and its calibration table.

:func:`add_run_figures` draws, from a finished run's results: GNSS fix classes (every epoch) with
the residuals of the used epochs over time; position and attitude 1-sigma over time; the
separation of the step-3 and final step-6 trajectories against their combined 1-sigma.
:func:`calibration_vs_prior` builds the rows of the calibration table (report key
``calibration_vs_prior``).  The trajectories are the steps' typed results
(:mod:`kls_fusion.pipeline.trajectories`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from kls_fusion.pipeline.report import Figures, calibration_priors, calibration_rows

if TYPE_CHECKING:
    from kls_fusion.pipeline.run_state import Run
    from kls_fusion.pipeline.trajectories import AdjustedTrajectory


def add_run_figures(figs: Figures, run: Run, final: AdjustedTrajectory) -> None:
    """GNSS, sigma-over-time and step-separation figures of ``run`` into ``figs``."""
    from kls_fusion.geometry import so3
    from kls_fusion.pipeline.trajectories import gnss_fit, output_times

    t_ref = run.imu.t_ns[0]
    ep = run.epochs
    fit = gnss_fit(ep, final)
    figs.gnss((ep.t_ns - t_ref) * 1e-9, ep.quality, fit.residual, (fit.t_ns - t_ref) * 1e-9)
    t = output_times(run.cfg, final)[::10]
    sig = final.sigma_at(t)
    if sig is not None:
        figs.sigma_over_time((t - t_ref) * 1e-9, sig[0], np.degrees(sig[1]),
                             "Trajectory 1-sigma over time (final adjustment)")
    steps = [s for s in run.trajectories if s == "gnss_imu"]
    joints = [s for s in run.trajectories if s == "joint" or s.startswith("joint.")]
    if steps and joints:
        a, b = run.trajectories[steps[0]], run.trajectories[joints[-1]]
        (a0, a1), (b0, b1) = a.time_range_ns(), b.time_range_ns()
        tt = t[(t >= max(a0, b0)) & (t <= min(a1, b1))]
        sa, sb = a.sigma_at(tt), b.sigma_at(tt)
        if len(tt) >= 2 and sa is not None and sb is not None:
            (pa, Ra), (pb, Rb) = a.trajectory_at(tt), b.trajectory_at(tt)
            dth = so3.log(np.einsum("nij,nkj->nik", Ra, Rb))
            figs.step_separation((tt - t_ref) * 1e-9, pa - pb, np.degrees(dth), np.hypot(sa[0], sb[0]),
                                 np.degrees(np.hypot(sa[1], sb[1])), "step 3", f"step 6 ({joints[-1]})")


def calibration_vs_prior(run: Run) -> list[dict[str, Any]]:
    """Rows of the calibration table of the run's last adjustment (step 6, else step 3)."""
    for step in reversed([s for s in run.trajectories if s == "gnss_imu" or s.startswith("joint")]):
        cal = (run.report.get(step) or {}).get("calibration")
        if cal:
            return calibration_rows(cal, calibration_priors(run.cfg))
    return []
