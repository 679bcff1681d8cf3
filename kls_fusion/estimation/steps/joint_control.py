"""Ground control in step 6: control surfaces matched to the plane features, their rows in the
adjustment, and the per-item residuals of control and check surfaces.

:func:`attach_control` matches the in-range plane features, georeferenced at the starting state, to the
control surfaces (:func:`~kls_fusion.lidar.control_matching.match_control_planes`); a surface with at
least ``min_features`` matches enters the problem as point-to-plane rows
(:class:`~kls_fusion.estimation.residuals.control_residuals.ControlPlaneBlock`) with one survey-offset
unknown per surface and its prior ``N(0, max(sigma, sigma_floor)^2)``; the rows carry the features'
offset sigma and the plane constraints' robust loss.  The other surfaces are reported as unmatched.
The GNSS bias process (``gnss.correlated``) is what the control moves: a constant datum error of the
fixed epochs is a bias the planes and the GNSS cannot separate, the control surfaces can.

:func:`control_report` gives, at the solution, per control surface the matched features, the mean and
RMS of the feature centres' signed distances (m) and the estimated survey offset; per check surface
(held out, never in the adjustment) the same distances of the features matched to it at the solution;
and the totals: the RMS over surfaces of the per-surface mean distance, control and check, and their
ratio; and the checks of :func:`~kls_fusion.evaluation.quality.control_checks` (unmatched items, survey
offsets, check surfaces against the control).  Control points (targets) are listed as not used: target
centres are not extracted from the kinematic scan.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kls_fusion.estimation.residuals.control_residuals import (
    CONTROL_PLANE_OFFSETS,
    ControlPlaneBlock,
    control_plane_rows,
)
from kls_fusion.estimation.solver.problem import ParameterBlock, PriorResidual, Problem, RobustLoss
from kls_fusion.estimation.spline.trajectory import TrajectoryModel
from kls_fusion.evaluation.quality import control_checks
from kls_fusion.io.control import ControlPlanes, ControlSet
from kls_fusion.lidar.control_matching import ControlMatches, control_residual_report, match_control_planes
from kls_fusion.lidar.features import PlaneFeatures

CONTROL_PRIOR = "control_plane_offsets_prior"


@dataclass(frozen=True)
class ControlInput:
    """The control of a run: ``control`` enters the adjustment, ``check`` is only evaluated; the
    matching gates (deg, m, m), the least matched features of a used surface and the least survey
    1-sigma (m)."""

    control: ControlSet
    check: ControlSet
    max_angle_deg: float = 3.0
    max_distance: float = 0.15
    margin: float = 0.1
    min_features: int = 2
    sigma_floor: float = 0.001

    def match(self, c_map: np.ndarray, n_map: np.ndarray, planes: ControlPlanes) -> ControlMatches:
        return match_control_planes(c_map, n_map, planes, max_angle_deg=self.max_angle_deg,
                                    max_distance=self.max_distance, margin=self.margin)


@dataclass
class ControlState:
    """What :func:`attach_control` added: the matches used (``plane`` indexing ``control.planes``), the
    matched count per surface, which surfaces are used, their 1-sigma and the residual block (None
    without any used surface)."""

    input: ControlInput
    matches: ControlMatches
    counts: np.ndarray
    used: np.ndarray
    sigma: np.ndarray
    block: ControlPlaneBlock | None


def attach_control(base: Problem, model: TrajectoryModel, feats: PlaneFeatures, c_map: np.ndarray,
                   n_map: np.ndarray, ctrl: ControlInput, loss: RobustLoss | None) -> ControlState:
    """Match ``feats`` (georeferenced centres / normals ``c_map``, ``n_map`` at the starting state) to the
    control surfaces and add the used surfaces' rows, offsets and priors to ``base`` (module docstring)."""
    planes = ctrl.control.planes
    q = len(planes.ids)
    m = ctrl.match(c_map, n_map, planes) if q and len(feats) else ControlMatches(
        np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    counts = np.bincount(m.plane.astype(np.int64), minlength=q)
    used = counts >= max(ctrl.min_features, 1)
    keep = used[m.plane] if m.plane.size else np.zeros(0, bool)
    m = ControlMatches(m.feature[keep], m.plane[keep], m.residual[keep])
    sigma = np.maximum(np.asarray(planes.sigma, dtype=float), ctrl.sigma_floor)
    block = None
    if np.any(used):
        base.add_parameter(ParameterBlock(CONTROL_PLANE_OFFSETS, np.zeros(q)))
        base.add_residual(PriorResidual(CONTROL_PRIOR, CONTROL_PLANE_OFFSETS, np.arange(q), np.zeros(q), sigma))
        block = ControlPlaneBlock(model, control_plane_rows(feats, m, planes), loss)
        base.add_residual(block)
    return ControlState(ctrl, m, counts, used, sigma, block)


Entry = dict[str, float | int | str]  # one control item's report entry


def _stats(r: np.ndarray) -> Entry:
    return {"mean_m": float(np.mean(r)), "rms_m": float(np.sqrt(np.mean(r * r)))}


def _rms_of_means(per: dict[str, Entry]) -> float | None:
    means = [float(v["mean_m"]) for v in per.values() if v.get("features")]
    return float(np.sqrt(np.mean(np.square(means)))) if means else None


def control_report(state: ControlState, params: Mapping[str, ParameterBlock], c_map: np.ndarray,
                   n_map: np.ndarray) -> dict[str, object]:
    """Per-item residuals of the control and check surfaces at the solution (module docstring);
    ``c_map``, ``n_map``: the features' georeferenced centres / normals at the solution."""
    ctrl = state.input
    planes = ctrl.control.planes
    per: dict[str, Entry] = {}
    raw = state.block.raw(params) if state.block is not None else np.zeros(0)
    offsets = params[CONTROL_PLANE_OFFSETS].value if CONTROL_PLANE_OFFSETS in params else np.zeros(len(planes.ids))
    for j, pid in enumerate(planes.ids):
        entry: Entry = {"sigma_m": float(state.sigma[j]), "features_matched": int(state.counts[j])}
        if not state.used[j]:
            entry.update({"features": 0, "status": "unmatched",
                          "reason": f"{int(state.counts[j])} plane features matched (fewer than {ctrl.min_features}): "
                                    "not used"})
        else:
            r = raw[state.matches.plane == j]
            entry.update({"features": int(r.size), "status": "used", **_stats(r),
                          "survey_offset_m": float(offsets[j]),
                          "survey_offset_normalized": float(offsets[j] / state.sigma[j])})
        per[pid] = entry
    check_planes = ctrl.check.planes
    check: dict[str, Entry] = {}
    if len(check_planes.ids):
        cm = ctrl.match(c_map, n_map, check_planes)
        rep = control_residual_report(cm, check_planes)
        for j, (pid, v) in enumerate(rep["per_plane"].items()):
            check[pid] = dict(v, status="evaluated" if v["features"] else "unmatched",
                              sigma_m=float(check_planes.sigma[j]))
    points = {pid: {"status": "not used", "reason": "target centres are not extracted from the kinematic scan"}
              for pid in list(ctrl.control.points.ids) + list(ctrl.check.points.ids)}
    c_rms, k_rms = _rms_of_means(per), _rms_of_means(check)
    total: dict[str, float | int | None] = {"control_surfaces": len(planes.ids), "control_surfaces_used": int(np.count_nonzero(state.used)),
             "check_surfaces": len(check_planes.ids),
             "check_surfaces_matched": int(sum(1 for v in check.values() if v["features"])),
             "control_rows": int(len(state.matches.feature)),
             "control_mean_rms_m": c_rms, "check_mean_rms_m": k_rms,
             "check_over_control": (k_rms / c_rms if c_rms and k_rms is not None else None)}
    checks = [c.to_dict() for c in control_checks(per, check)]
    return {"control_surfaces": per, "check_surfaces": check, "control_points": points, "total": total,
            "checks": checks}
