"""The run's standstill intervals (``standstill.*``), detected once from the loaded inputs and
shared by steps 2, 3 and 6; the report's ``standstill`` section lists them."""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from kls_fusion.estimation.inertial.standstill import Standstill
    from kls_fusion.pipeline.run_state import Run


def run_standstill(run: Run) -> Standstill | None:
    """The standstill intervals of ``run`` (None when ``standstill.enabled`` is off); detected on
    the first call, kept on the run and written into ``run.report['standstill']``."""
    from kls_fusion.estimation.inertial.standstill import standstill_intervals

    if not run.cfg.standstill.enabled:
        return None
    if run.standstill is None:
        found = standstill_intervals(run.imu, run.data.frame_angles, run.epochs, run.cfg)
        run.standstill = found
        run.report["standstill"] = found.report()
        run.log(f"[standstill] {len(found.intervals)} interval(s), {found.report()['total_s']:.1f} s "
                f"(head rate {'removed' if found.encoder else 'not known: no encoder'})")
    return run.standstill
