"""Quality control: findings of every step as pass / warn / fail checks with a reason in plain words.

A :class:`Check` is one finding ("gnss_imu.convergence: fail: stopped at max_iterations 20 with
the cost still falling 3 %/iteration").  Steps put theirs into their report dicts under
``"checks"`` (a list of :meth:`Check.to_dict`); :func:`verdict` folds any number of them into the
run's ``quality`` section (the worst status wins).  A run whose verdict is ``fail`` ends with
:data:`kls_fusion.errors.EXIT_QUALITY` unless the user accepts it explicitly.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from kls_fusion.types import FAIL, PASS, STATUS_RANK, WARN, Check


def graded(name: str, value: float, warn_above: float, fail_above: float, what: str) -> Check:
    """A check of a figure against a warn and a fail threshold; ``what`` describes the figure in words
    (e.g. "normalized GNSS residual RMS"); the reason states value and limit."""
    if not value <= fail_above:  # NaN fails
        return Check(name, FAIL, f"{what} {value:.3g} above the limit {fail_above:.3g}", value, fail_above)
    if value > warn_above:
        return Check(name, WARN, f"{what} {value:.3g} above {warn_above:.3g}", value, warn_above)
    return Check(name, PASS, f"{what} {value:.3g} (limit {warn_above:.3g})", value, warn_above)


def worst(statuses: Iterable[str]) -> str:
    """The worst of pass / warn / fail (pass for none)."""
    return max(statuses, key=STATUS_RANK.__getitem__, default=PASS)


def verdict(checks: Iterable[Check], figures: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``quality`` section: overall status, a one-line summary, counts per status, the failed
    and warned reasons first, then every check; ``figures``: key figures of the run (name -> text
    or number) shown with the verdict."""
    items = list(checks)
    order = sorted(items, key=lambda c: -STATUS_RANK[c.status])
    status = worst(c.status for c in items)
    bad = [c.name for c in order if c.status == status and status != PASS]
    summary = (f"{status}: " + ", ".join(bad[:6]) + (" ..." if len(bad) > 6 else "")) if bad else \
        f"pass: all {len(items)} checks passed"
    out: dict[str, Any] = {
        "status": status,
        "summary": summary,
        "counts": {s: sum(c.status == s for c in items) for s in (PASS, WARN, FAIL)},
        "checks": [c.to_dict() for c in order],
    }
    if figures:
        out["figures"] = dict(figures)
    return out


def format_verdict(quality: Mapping[str, Any], *, limit: int = 12) -> str:
    """Lines for the terminal summary: the verdict, the failed / warned checks with reasons, and
    the key figures."""
    counts = quality.get("counts", {})
    lines = [f"quality: {str(quality.get('status', PASS)).upper()} ({counts.get(FAIL, 0)} fail, "
             f"{counts.get(WARN, 0)} warn, {counts.get(PASS, 0)} pass)"]
    shown = [c for c in quality.get("checks", []) if c.get("status") != PASS][:limit]
    lines += [f"  {c['status']}: {c['check']}: {c['reason']}" for c in shown]
    for k, v in quality.get("figures", {}).items():
        lines.append(f"  {k}: {v}")
    return "\n".join(lines)


# ------------------------------------------------------------------------ limits

DOWNWEIGHTED_WARN = 0.10  # fraction of a group's residuals the robust loss downweighted
DOWNWEIGHTED_FAIL = 0.25
GNSS_CHI2_3DOF_999 = 16.27  # chi-square with 3 degrees of freedom, 99.9 %
GNSS_OUTSIDE_WARN = 0.05  # fraction of fixes whose residual lies outside their reported covariance's 99.9 % ellipsoid
GNSS_OUTSIDE_FAIL = 0.20
AGREEMENT_WARN_SIGMA = 3.0  # RMS of the difference of two steps' trajectories in units of their combined 1-sigma
AGREEMENT_FAIL_SIGMA = 5.0
# the final GNSS/IMU/LiDAR trajectory's heading 1-sigma (median over the run), deg: a survey-grade
# cloud needs a heading of a few 0.01 deg (the nominal 60 s bike demo: 0.015 deg); at 0.08 deg a
# point 30 m away is 4 cm off sideways (randomized 30 s runs with 0.28-0.92 deg heading errors
# report 0.097-0.40 deg)
HEADING_SIGMA_WARN_DEG = 0.04
HEADING_SIGMA_FAIL_DEG = 0.08

_STEP_WORDS = {"kalman": "step 2 (Kalman/RTS)", "gnss_imu": "step 3 (GNSS/IMU adjustment)",
               "joint": "step 6 (GNSS/IMU/LiDAR adjustment)"}


def step_words(step: str) -> str:
    """'step 3 (GNSS/IMU adjustment)' for 'gnss_imu' (outer rounds 'joint.2': '... round 2')."""
    kind, _, k = step.partition(".")
    words = _STEP_WORDS.get(kind, kind)
    return f"{words} round {k}" if k else words


def _grade(name: str, value: float, warn_above: float, fail_above: float, text: str, advice: str, *,
           percent: bool = False) -> Check:
    """Like :func:`graded`, with the advice appended to a warn / fail reason; ``percent``: the value
    and limits are fractions shown in %."""
    def show(x: float) -> str:
        return f"{100 * x:.3g} %" if percent else f"{x:.3g}"

    if not value <= fail_above:  # NaN fails
        return Check(name, FAIL, f"{text} {show(value)}, above the limit {show(fail_above)}: {advice}", value,
                     fail_above)
    if value > warn_above:
        return Check(name, WARN, f"{text} {show(value)}, above {show(warn_above)}: {advice}", value, warn_above)
    return Check(name, PASS, f"{text} {show(value)} (limit {show(warn_above)})", value, warn_above)


def _axes(values: Any, fmt: str = "{:.2f}") -> str:
    v = np.atleast_1d(np.asarray(values, dtype=float))
    return " / ".join(fmt.format(x) for x in v)


# ------------------------------------------------------------------------ robust loss


_ROBUST_ADVICE = {
    "gnss": "the fixes disagree with the trajectory more than their reported covariances allow (antenna lever "
            "arm, GNSS/IMU time offset, multipath, too optimistic receiver covariances)",
    "plane": "the scanned planes disagree more than their point scatter allows (scanner mount, point time, "
             "or trajectory errors)",
}
_ROBUST_WORDS = {"gnss": "GNSS", "plane": "plane"}


def robust_loss_checks(step: str, residuals: Mapping[str, Any] | None, *,
                       huber: Iterable[str] = ("gnss",)) -> list[Check]:
    """The share of a group's residuals the robust loss downweighted (``to_report()["residuals"]``
    of steps 3 and 6), against :data:`DOWNWEIGHTED_WARN` / :data:`DOWNWEIGHTED_FAIL`, for the groups
    in ``huber`` (a Huber loss leaves residuals inside its threshold whole, so its count of
    downweighted ones counts outliers; a Cauchy loss downweights every residual).  The normalized
    residual RMS, convergence and priors are the step's own checks
    (:mod:`kls_fusion.estimation.precision.step_checks`)."""
    out: list[Check] = []
    for group in tuple(huber):
        st = (residuals or {}).get(group)
        if not isinstance(st, Mapping) or not st.get("n"):
            continue
        n_down = int(st.get("downweighted", 0) or 0)
        out.append(_grade(f"{step}.residuals.{group}_downweighted", n_down / int(st["n"]), DOWNWEIGHTED_WARN,
                          DOWNWEIGHTED_FAIL, f"{step_words(step)}: the robust loss downweighted {n_down} of {st['n']} "
                          f"{_ROBUST_WORDS.get(group, group)} residuals,", _ROBUST_ADVICE.get(group, ""), percent=True))
    return out


# ------------------------------------------------------------------------ GNSS fit


def gnss_covariance_check(step: str, residual_enu: np.ndarray, cov: np.ndarray) -> Check | None:
    """GNSS residuals (measured - modelled antenna, (n, 3) m) against the reported covariances
    ((n, 3, 3) m^2, divided by the epochs' weights): the share of fixes outside their 99.9 %
    ellipsoid (chi-square 3 dof > 16.27), > :data:`GNSS_OUTSIDE_WARN` warns, > :data:`GNSS_OUTSIDE_FAIL`
    fails.  None without fixes."""
    r = np.asarray(residual_enu, dtype=float).reshape(-1, 3)
    C = np.asarray(cov, dtype=float).reshape(-1, 3, 3)
    ok = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(C.reshape(-1, 9)), axis=1)
    if not np.any(ok):
        return None
    r, C = r[ok], C[ok]
    d2 = np.einsum("ni,ni->n", r, np.linalg.solve(C, r[:, :, None])[:, :, 0])
    share = float(np.mean(d2 > GNSS_CHI2_3DOF_999))
    rms_cm = 100 * np.sqrt(np.mean(r * r, axis=0))
    what = (f"{step_words(step)}: GNSS residual RMS E/N/U {_axes(rms_cm, '{:.1f}')} cm, mean chi-square per axis "
            f"{float(np.mean(d2)) / 3:.2f} against the reported covariances; "
            f"{int(np.count_nonzero(d2 > GNSS_CHI2_3DOF_999))} of {len(r)} fixes outside their 99.9 % ellipsoid,")
    return _grade(f"{step}.gnss_covariance", share, GNSS_OUTSIDE_WARN, GNSS_OUTSIDE_FAIL, what, _ROBUST_ADVICE["gnss"],
                  percent=True)


# ------------------------------------------------------------------------ agreement of steps


def agreement_check(name: str, first: str, second: str, what: str, difference: np.ndarray, sigma: np.ndarray,
                    *, scale: float, unit: str) -> Check | None:
    """Two steps' trajectories compared at common times: ``difference`` (n, 3) and the combined
    1-sigma ``sigma`` (n, 3) (same units, e.g. m about E/N/U or rad about the map axes); the RMS
    of difference / sigma of the worst axis, > :data:`AGREEMENT_WARN_SIGMA` warns, >
    :data:`AGREEMENT_FAIL_SIGMA` fails.  ``scale`` / ``unit``: display of the differences."""
    d = np.asarray(difference, dtype=float).reshape(-1, 3)
    s = np.asarray(sigma, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(s) & (s > 0), axis=1)
    if not np.any(ok):
        return None
    d, s = d[ok], s[ok]
    z = np.sqrt(np.mean((d / s) ** 2, axis=0))
    rms = np.sqrt(np.mean(d * d, axis=0)) * scale
    text = (f"{first} and {second} {what} differ by RMS E/N/U {_axes(rms, '{:.3g}')} {unit}, "
            f"{_axes(z, '{:.2f}')} times their combined 1-sigma; largest")
    return _grade(name, float(np.max(z)), AGREEMENT_WARN_SIGMA, AGREEMENT_FAIL_SIGMA, text,
                  "one of the two solutions is off (a GNSS outlier run, lever arm, time offset or IMU noise model "
                  "the two steps weigh differently)")


def heading_sigma_check(step: str, heading_sigma_deg: np.ndarray) -> Check | None:
    """The final trajectory's heading 1-sigma (deg, over the run; median) against
    :data:`HEADING_SIGMA_WARN_DEG` / :data:`HEADING_SIGMA_FAIL_DEG`.  With honest sigmas (variance
    components on) a run whose data do not determine the heading -- little horizontal
    acceleration, time-correlated GNSS errors, IMU noise far above its datasheet -- says so here
    instead of passing with a heading of tenths of a degree."""
    s = np.asarray(heading_sigma_deg, dtype=float).ravel()
    s = s[np.isfinite(s)]
    if not s.size:
        return None
    med = float(np.median(s))
    text = f"{step_words(step)} heading 1-sigma (deg; median over the run, max {float(np.max(s)):.3g})"
    return _grade(f"{step}.heading_sigma", med, HEADING_SIGMA_WARN_DEG, HEADING_SIGMA_FAIL_DEG, text,
                  "the data do not determine the heading well enough for a survey-grade cloud (drive with more "
                  "turns and speed changes, check the GNSS quality and the IMU noise estimates)")


# ------------------------------------------------------------------------ Kalman filter


# ------------------------------------------------------------------------ folding


def collect_checks(report: Mapping[str, Any], *, skip: tuple[str, ...] = ("quality",)) -> list[Check]:
    """Every ``"checks"`` list anywhere in a report dict (a step's ``to_report()["checks"]``,
    ``report["kalman"]["stats"]["checks"]``, ...), as Checks; entries without ``check`` / ``status`` /
    ``reason`` or with an unknown status are left out.  Top-level keys in ``skip`` are not searched."""
    found: list[Check] = []

    def walk(node: Any, top: bool) -> None:
        if isinstance(node, Mapping):
            for k, v in node.items():
                if top and k in skip:
                    continue
                if k == "checks" and isinstance(v, list):
                    for item in v:
                        if isinstance(item, Mapping) and {"check", "status", "reason"} <= set(item):
                            try:
                                found.append(Check.from_dict(item))
                            except (TypeError, ValueError):
                                pass
                else:
                    walk(v, False)
        elif isinstance(node, list):
            for v in node:
                walk(v, False)

    walk(report, True)
    return found


def merge_checks(*groups: Iterable[Check]) -> list[Check]:
    """Checks in order with one per name: the worse status of two of the same name wins (a tie:
    the later group's, so checks a step made itself override the generic ones)."""
    by_name: dict[str, Check] = {}
    for group in groups:
        for c in group:
            old = by_name.get(c.name)
            if old is None or STATUS_RANK[c.status] >= STATUS_RANK[old.status]:
                by_name[c.name] = c
    return list(by_name.values())


def require_acceptable(quality: Mapping[str, Any], *, accept: bool, out: Any = None) -> None:
    """QualityError naming the failed checks when the verdict is fail (unless ``accept``)."""
    from kls_fusion.errors import QualityError

    if quality.get("status") != FAIL or accept:
        return
    failed = [str(c.get("check")) for c in quality.get("checks", []) if c.get("status") == FAIL]
    where = f" to {out}" if out is not None else ""
    raise QualityError(f"quality control failed: {len(failed)} checks failed ({', '.join(failed)}); their reasons "
                       f"are in the summary above and in report.html. Every output was written{where}; pass "
                       "--accept-quality to accept these results anyway (exit code 0)")


# ------------------------------------------------------------------------ ground control

CHECK_AGREEMENT_WARN = 1.5  # check surfaces' mean offsets (RMS) over the level the control and the survey allow
CHECK_AGREEMENT_FAIL = 3.0
SURVEY_OFFSET_WARN = 3.0  # a control surface's estimated survey offset, in its survey sigmas


def control_checks(per_control: Mapping[str, Mapping[str, float | int | str]],
                   per_check: Mapping[str, Mapping[str, float | int | str]]) -> list[Check]:
    """Checks of the ground control (:mod:`kls_fusion.estimation.steps.joint_control`):

    * ``control.unmatched``: control or check surfaces no plane feature matched (warn, named);
    * ``control.survey_offsets``: used surfaces whose estimated survey offset exceeds
      :data:`SURVEY_OFFSET_WARN` of their sigma (warn: the surface disagrees with the rest of the control);
    * ``control.check_agreement``: the RMS over the check surfaces of their mean offset, over the larger
      of the control surfaces' (RMS of their mean residuals) and the check surfaces' survey sigma (RMS),
      against :data:`CHECK_AGREEMENT_WARN` / :data:`CHECK_AGREEMENT_FAIL`.
    """
    out: list[Check] = []
    unmatched = [k for k, v in list(per_control.items()) + list(per_check.items()) if not v.get("features")]
    n_items = len(per_control) + len(per_check)
    out.append(Check("control.unmatched", WARN if unmatched else PASS,
                     (f"{len(unmatched)} of {n_items} control items matched no plane feature and were not used: "
                      + ", ".join(unmatched[:8]) + ": check their coordinates, CRS and that the run saw them")
                     if unmatched else f"all {n_items} control surfaces matched plane features",
                     float(len(unmatched)), 0.0))
    used = {k: v for k, v in per_control.items() if v.get("features")}
    big = [k for k, v in used.items() if abs(float(v.get("survey_offset_normalized", 0.0))) > SURVEY_OFFSET_WARN]
    if used:
        out.append(Check("control.survey_offsets", WARN if big else PASS,
                         (f"control surfaces {', '.join(big)} moved by more than {SURVEY_OFFSET_WARN:g} survey sigma "
                          "against the adjustment: a survey error or a wrong surface") if big else
                         f"the survey offsets of {len(used)} control surfaces are within {SURVEY_OFFSET_WARN:g} sigma"))
    checked = [v for v in per_check.values() if v.get("features")]
    if used and checked:
        level_control = float(np.sqrt(np.mean([float(v["mean_m"]) ** 2 for v in used.values()])))
        level_survey = float(np.sqrt(np.mean([float(v.get("sigma_m", 0.0)) ** 2 for v in checked])))
        check_rms = float(np.sqrt(np.mean([float(v["mean_m"]) ** 2 for v in checked])))
        ratio = check_rms / max(level_control, level_survey, 1e-6)
        out.append(_grade("control.check_agreement", ratio, CHECK_AGREEMENT_WARN, CHECK_AGREEMENT_FAIL,
                          f"check surfaces' mean offset {1e3 * check_rms:.1f} mm RMS over the control's "
                          f"{1e3 * max(level_control, level_survey):.1f} mm:",
                          "the control does not hold where it is not observed (too few control surfaces, one "
                          "direction unconstrained, or a survey error)"))
    return out
