"""The report's figures of a run's precision and of its steps' agreement, and its calibration table.

:func:`add_run_figures` draws, from a finished run's results: GNSS fix classes (every epoch) with
the residuals of the used epochs over time; position and attitude 1-sigma over time; the
separation of the step-3 and final step-6 trajectories against their combined 1-sigma.
:func:`calibration_vs_prior` builds the rows of the calibration table (report key
``calibration_vs_prior``).  The trajectory helpers come from :mod:`kls_fusion.pipeline.process`
(``gnss_residuals``, ``map_sigma``, ``output_times``, ``_pose_at``, ``_time_range``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from kls_fusion.pipeline.report import Figures, calibration_priors, calibration_rows


def add_run_figures(figs: Figures, run: Any, final: Any) -> None:
    """GNSS, sigma-over-time and step-separation figures of ``run`` (a process Run) into ``figs``."""
    from kls_fusion.geometry import so3
    from kls_fusion.pipeline import process as p

    t_ref = run.imu.t_ns[0]
    ep = run.epochs
    tg, rg = p.gnss_residuals(run, final)
    figs.gnss((ep.t_ns - t_ref) * 1e-9, ep.quality, rg, tg)
    t = p.output_times(run, final)[::10]
    sig = p.map_sigma(final, t)
    if sig is not None:
        figs.sigma_over_time((t - t_ref) * 1e-9, sig[0], np.degrees(sig[1]),
                             "Trajectory 1-sigma over time (final adjustment)")
    steps = [s for s in run.results if s == "gnss_imu"]
    joints = [s for s in run.results if s == "joint" or s.startswith("joint.")]
    if steps and joints:
        a, b = run.results[steps[0]], run.results[joints[-1]]
        (a0, a1), (b0, b1) = p._time_range(a), p._time_range(b)
        tt = t[(t >= max(a0, b0)) & (t <= min(a1, b1))]
        sa, sb = p.map_sigma(a, tt), p.map_sigma(b, tt)
        if len(tt) >= 2 and sa is not None and sb is not None:
            (pa, Ra), (pb, Rb) = p._pose_at(a, tt), p._pose_at(b, tt)
            dth = so3.log(np.einsum("nij,nkj->nik", Ra, Rb))
            figs.step_separation((tt - t_ref) * 1e-9, pa - pb, np.degrees(dth), np.hypot(sa[0], sb[0]),
                                 np.degrees(np.hypot(sa[1], sb[1])), "step 3", f"step 6 ({joints[-1]})")


def calibration_vs_prior(run: Any) -> list[dict[str, Any]]:
    """Rows of the calibration table of the run's last adjustment (step 6, else step 3)."""
    for step in reversed([s for s in run.results if s == "gnss_imu" or s.startswith("joint")]):
        cal = (run.report.get(step) or {}).get("calibration")
        if cal:
            return calibration_rows(cal, calibration_priors(run.cfg))
    return []
