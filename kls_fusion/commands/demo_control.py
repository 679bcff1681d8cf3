"""``kls-fusion demo --control``: the demo's run repeated with control surfaces of the simulated scene.

:data:`CONTROL_SURFACES` patches within :data:`PATCH_MAX_DISTANCE_M` of the route
(:func:`kls_fusion.sim.control.control_surfaces`, survey 1-sigma :data:`SURVEY_SIGMA_M` along the normal)
are written to ``sim/control.geojson`` (EPSG:4979); up to :data:`CHECK_SURFACES` of them are held out as
check surfaces (``control.check_ids``, :func:`check_ids`).  The run folder ``run/`` is
copied to ``run_control/`` without its clouds and resumed there with the control (steps 2-5 are reused:
they do not read the ``control`` section), then evaluated into ``eval_control/``.
"""
from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from kls_fusion.config import Config, replace

if TYPE_CHECKING:
    from kls_fusion.evaluation.evaluate import PreparedReference
    from kls_fusion.sim.dataset import SimResult

CONTROL_SURFACES = 8
CHECK_SURFACES = 3
SURVEY_SIGMA_M = 0.003
PATCH_MAX_DISTANCE_M = 20.0  # from the route


def check_ids(normals: list[np.ndarray], ids: list[str], n_check: int = CHECK_SURFACES) -> list[str]:
    """The patches held out: the first patch facing each map axis stays control; of the others every
    second one (from the first) is a check patch, at most ``n_check``."""
    seen: set[int] = set()
    check: list[str] = []
    alternate = True
    for n, pid in zip(normals, ids):
        axis = int(np.argmax(np.abs(n)))
        if axis not in seen:
            seen.add(axis)
            continue
        if alternate and len(check) < n_check:
            check.append(pid)
        alternate = not alternate
    return check


def _section(rep: Mapping[str, object], key: str) -> Mapping[str, object]:
    v = rep.get(key)
    return v if isinstance(v, Mapping) else {}


def format_control(rep: Mapping[str, object]) -> str:
    """The control and check surfaces' residuals (mm) as a table (``rep``: report.json ``control``)."""
    lines = [f"{'control item':<16}{'role':>9}{'status':>11}{'features':>10}{'mean [mm]':>11}{'RMS [mm]':>10}"]
    for role, key in (("control", "control_surfaces"), ("check", "check_surfaces")):
        for pid, v in _section(rep, key).items():
            if not isinstance(v, Mapping):
                continue
            n = int(v.get("features", 0) or 0)
            mean = f"{1e3 * float(v['mean_m']):>11.1f}{1e3 * float(v['rms_m']):>10.1f}" if n else f"{'':>21}"
            lines.append(f"{pid:<16}{role:>9}{str(v.get('status', '')):>11}{n:>10}{mean}")
    t = _section(rep, "total")

    def mm(x: object) -> str:
        return f"{1e3 * x:.1f} mm" if isinstance(x, (int, float)) else "n/a"

    ratio = t.get("check_over_control")
    lines.append(f"RMS of the per-surface mean: control {mm(t.get('control_mean_rms_m'))}, check "
                 f"{mm(t.get('check_mean_rms_m'))}"
                 + (f" (check / control {ratio:.2f})" if isinstance(ratio, (int, float)) else ""))
    return "\n".join(lines)


def run_with_control(sim: SimResult, sim_dir: Path, cfg: Config, out: Path, ref: PreparedReference
                     ) -> tuple[dict[str, object], dict[str, object], str]:
    """(evaluation of the run with control, its control report, the table) (module docstring)."""
    from kls_fusion.evaluation.evaluate import evaluate_files
    from kls_fusion.geometry.local_frame import LocalFrame
    from kls_fusion.pipeline.process import process
    from kls_fusion.sim.control import control_surfaces, write_control_geojson

    t = np.linspace(0.5, max(sim.duration_s - 0.5, 1.0), 600)
    path, _ = sim.truth.pose(t)
    patches = control_surfaces(sim.scene, path, count=CONTROL_SURFACES, sigma=SURVEY_SIGMA_M, seed=sim.settings.seed,
                               max_distance=PATCH_MAX_DISTANCE_M)
    f = write_control_geojson(sim_dir / "control.geojson", patches, LocalFrame(sim.settings.site_origin_lla))
    check = check_ids([q.normal for q in patches], [q.id for q in patches])
    run_dir = out / "run_control"
    shutil.copytree(out / "run", run_dir, ignore=shutil.ignore_patterns("*.laz", ".kls_fusion.lock"))
    print(f"[demo] processing with {len(patches) - len(check)} control and {len(check)} check surfaces "
          f"({f}) -> {run_dir}", file=sys.stderr)
    process(sim_dir / "bag", replace(cfg, control={"file": str(f), "check_ids": check}), run_dir, resume=True)
    print("[demo] evaluating run_control/cloud.laz", file=sys.stderr)
    ev = evaluate_files(run_dir / "cloud.laz", ref, trajectory=run_dir / "trajectory.tum",
                        truth=sim_dir / "truth" / "trajectory.tum", out=out / "eval_control")
    rep: dict[str, object] = json.loads((run_dir / "report.json").read_text()).get("control", {})
    summary = {"file": str(f), "check_ids": check, "report": rep,
               "true_survey_error_m": {q.id: q.true_offset_error for q in patches}}
    return {k: v for k, v in ev.items() if k != "text"}, summary, format_control(rep)
