"""Quality checks of an adjustment (steps 3 and 6), as :class:`kls_fusion.types.Check`.

* ``convergence``: fail when the solver stopped at its iteration limit with the cost still
  falling by more than its tolerance (the reason gives the last relative decrease per
  iteration); warn when it stopped for another reason than convergence (rejected steps).
* ``prior.<parameter>``: each estimated calibration component against its prior: more than
  ``PRIOR_WARN_SIGMA`` (3) prior sigmas from the prior mean warns, more than ``PRIOR_FAIL_SIGMA``
  (5) fails (a configured value that far off, or data that pull it there, make the result
  untrustworthy either way).
* ``residuals.<group>``: the normalized residual RMS of gyro, accelerometer, GNSS per fix class,
  plane offsets and tilts, sqrt(r^T r / redundancy) with the redundancy from the information
  matrix (:mod:`kls_fusion.estimation.precision.variance_components`; the IMU rows have next to none while
  the splines' knots sit at the IMU rate: "not testable"): the sigmas are right when it is ~1.  Warn outside [``RESIDUAL_WARN_LOW``, ``RESIDUAL_WARN_HIGH``] = [0.5, 2];
  fail above ``RESIDUAL_FAIL_HIGH`` = 5 (sigmas 5x too small: every 1-sigma the run reports is
  5x too small).  Too small an RMS only warns (the sigmas are pessimistic, not wrong results).
  With variance components on, the residuals are whitened with the estimated sigmas and the
  ``variance_factor.<group>`` checks carry the finding.
* ``observability``: warn naming the calibration components held at their priors (the data
  did not determine them and they lie along the GNSS datum), with their sigma ratios and datum
  correlations.
* ``variance_factor.<group>``: warn when an estimated sigma factor is outside [0.5, 2]
  ("gyro noise 28x the configured density"), fail outside [0.02, 50] (a configured noise that far off
  is a wrong configuration: 100x too small, a unit mix-up).
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kls_fusion.types import FAIL, PASS, WARN, Check

PRIOR_WARN_SIGMA = 3.0
PRIOR_FAIL_SIGMA = 5.0
RESIDUAL_WARN_LOW, RESIDUAL_WARN_HIGH, RESIDUAL_FAIL_HIGH = 0.5, 2.0, 5.0
FACTOR_WARN_LOW, FACTOR_WARN_HIGH = 0.5, 2.0
FACTOR_FAIL_LOW, FACTOR_FAIL_HIGH = 0.02, 50.0  # a configured sigma this far off is a wrong config, not vibration
FACTOR_WORDS = {"gyro": "gyro noise", "accel": "accelerometer noise", "gnss": "GNSS sigma",
                "gnss_fixed": "GNSS sigma (fixed epochs)", "gnss_float": "GNSS sigma (float epochs)",
                "gnss_single": "GNSS sigma (single epochs)", "gnss_none": "GNSS sigma (epochs of no fix class)", "plane_offset": "plane offset sigma",
                "plane_tilt": "plane tilt sigma"}
FACTOR_REFERENCE = {"gyro": "the configured density", "accel": "the configured density"}
# the config keys that set each calibration component's prior (named in a failed prior check)
PRIOR_KEYS = {"l_gnss": "extrinsics.l_gnss / l_gnss_sigma", "l_scanner": "extrinsics.l_scanner / l_scanner_sigma",
              "boresight": "extrinsics.boresight_rpy_deg / boresight_sigma_deg", "imu_delay": "imu.delay_s / delay_sigma_s",
              "gyro_scale": "imu.gyro.scale_prior_ppm / scale_prior_sigma_ppm",
              "accel_scale": "imu.accel.scale_sigma_ppm",
              "gyro_bias_turn_on": "imu.gyro.bias_prior / bias_prior_sigma (turn_on_bias_sigma)",
              "accel_bias_turn_on": "imu.accel.turn_on_bias_sigma"}


def convergence_check(step: str, lm: Mapping[str, Any], max_iterations: int, tolerance: float) -> Check:
    name = f"{step}.convergence"
    if lm.get("converged"):
        return Check(name, PASS, f"converged after {lm.get('iterations')} iterations ({lm.get('reason')})",
                     float(lm.get("iterations", 0)), float(max_iterations))
    hist = [h.get("cost") for h in lm.get("history", []) if h.get("cost") is not None]
    rel = 0.0
    if len(hist) >= 2 and hist[-2] > 0:
        rel = (hist[-2] - hist[-1]) / hist[-2]
    if lm.get("reason") == "max_iterations" and rel > tolerance:
        return Check(name, FAIL, f"stopped at max_iterations {max_iterations} with the cost still falling "
                     f"{100 * rel:.2g} % in the last iteration (tolerance {100 * tolerance:.2g} %): raise "
                     "solver.max_iterations", rel, tolerance)
    return Check(name, WARN, f"stopped ({lm.get('reason')}) after {lm.get('iterations')} iterations without "
                 f"meeting the tolerance; last relative decrease {rel:.2g}", rel, tolerance)


def prior_checks(step: str, entries: list[dict[str, Any]]) -> list[Check]:
    """One check per calibration component entry (with ``deviation_prior_sigma``)."""
    out = []
    for e in entries:
        z = abs(float(e.get("deviation_prior_sigma", 0.0)))
        what = f"{e['parameter']}{('.' + e['axis']) if e['axis'] else ''}"
        name = f"{step}.prior.{what}"
        txt = f"{what} is {z:.2g} prior sigmas from its configured value"
        if not z <= PRIOR_FAIL_SIGMA:
            keys = PRIOR_KEYS.get(e["parameter"])
            out.append(Check(name, FAIL, txt + f" (limit {PRIOR_FAIL_SIGMA:g}): the configured value or its sigma "
                             "is wrong, or the data are" + (f"; check {keys}" if keys else ""), z, PRIOR_FAIL_SIGMA))
        elif z > PRIOR_WARN_SIGMA:
            out.append(Check(name, WARN, txt + f" (above {PRIOR_WARN_SIGMA:g})", z, PRIOR_WARN_SIGMA))
        else:
            out.append(Check(name, PASS, txt, z, PRIOR_WARN_SIGMA))
    return out


def residual_checks(step: str, estimates: list[dict[str, Any]], vce_on: bool) -> list[Check]:
    """One check per observation group from its Helmert estimate (``variance_components.estimate``):
    the normalized residual RMS is sqrt(r^T r / redundancy), which is 1 when the sigmas are right
    whatever share of the group the unknowns absorb."""
    out = []
    for e in estimates:
        g = e["group"]
        words = FACTOR_WORDS.get(g, g).replace(" noise", "").replace(" sigma", "")
        name = f"{step}.residuals.{g}"
        if not e["estimable"]:
            out.append(Check(name, PASS, f"{words} residuals not testable: redundancy {e['redundancy']:.3g} of "
                             f"{e['n']} rows (the unknowns follow these measurements)"))
            continue
        rms = float(np.sqrt(max(float(e["factor"]), 0.0)))
        whom = "estimated" if vce_on else "configured"
        basis = (f"over a redundancy of {e['redundancy']:.4g}" if e.get("method", "helmert") == "helmert" else
                 "from the samples' second differences (the splines leave these rows no redundancy)")
        txt = f"normalized {words} residual RMS {rms:.3g} {basis} (with the {whom} sigmas; 1 = as modelled)"
        remedy = "" if vce_on else "; solver.variance_components: true estimates them from the data"
        if not rms <= RESIDUAL_FAIL_HIGH:
            out.append(Check(name, FAIL, txt + f", above the limit {RESIDUAL_FAIL_HIGH:g}: the {words} sigmas are "
                             f"far too small, and so is every 1-sigma the step reports{remedy}", rms,
                             RESIDUAL_FAIL_HIGH))
        elif rms > RESIDUAL_WARN_HIGH:
            out.append(Check(name, WARN, txt + f", above {RESIDUAL_WARN_HIGH:g}{remedy}", rms, RESIDUAL_WARN_HIGH))
        elif rms < RESIDUAL_WARN_LOW:
            out.append(Check(name, WARN, txt + f", below {RESIDUAL_WARN_LOW:g} (sigmas pessimistic)", rms,
                             RESIDUAL_WARN_LOW))
        else:
            out.append(Check(name, PASS, txt, rms, RESIDUAL_WARN_HIGH))
    return out


def observability_check(step: str, entries: list[dict[str, Any]], max_ratio: float) -> Check:
    weak = [e for e in entries if not e["observable"]]
    name = f"{step}.observability"
    if not weak:
        return Check(name, PASS, f"every estimated calibration component observable (posterior/prior sigma "
                     f"<= {max_ratio:g}, or weak off the GNSS datum)", 0.0, max_ratio)
    def item(e: dict[str, Any]) -> str:
        rho = e.get("datum_correlation")
        return (f"{e['parameter']}{('.' + e['axis']) if e['axis'] else ''} ({e['sigma_ratio']:.2f}"
                + (f", datum correlation {rho:.2f})" if rho is not None else ")"))

    gauge = any(e.get("datum_correlation") is not None for e in weak)
    return Check(name, WARN, f"not observable from this run, held at the configured value: "
                 f"{', '.join(item(e) for e in weak)} (posterior/prior sigma above {max_ratio:g}"
                 + (", along the GNSS datum)" if gauge else ")"), float(len(weak)), max_ratio)


def variance_factor_checks(step: str, vf: Mapping[str, Any] | None) -> list[Check]:
    out: list[Check] = []
    if not vf:
        return out
    for g, d in vf.get("groups", {}).items():
        s = float(d["sigma_factor"])
        words = FACTOR_WORDS.get(g, g)
        ref = FACTOR_REFERENCE.get(g, "the configured one")
        name = f"{step}.variance_factor.{g}"
        txt = f"{words} {s:.2g}x {ref}"
        if s >= FACTOR_FAIL_HIGH or s <= FACTOR_FAIL_LOW:
            out.append(Check(name, FAIL, txt + f" (estimated from the residuals; outside [{FACTOR_FAIL_LOW:g}, "
                             f"{FACTOR_FAIL_HIGH:g}]): the configured noise is wrong, correct the configuration",
                             s, FACTOR_FAIL_HIGH))
        elif s > FACTOR_WARN_HIGH or s < FACTOR_WARN_LOW:
            out.append(Check(name, WARN, txt + f" (estimated from the residuals; outside [{FACTOR_WARN_LOW:g}, "
                             f"{FACTOR_WARN_HIGH:g}]): correct the configuration", s, FACTOR_WARN_HIGH))
        else:
            out.append(Check(name, PASS, txt, s, FACTOR_WARN_HIGH))
    if vf.get("converged") is False:
        out.append(Check(f"{step}.variance_factors.convergence", WARN,
                         f"variance factors still changing after {vf.get('iterations')} iterations"))
    return out


def step_checks(step: str, lm: Mapping[str, Any], residual_estimates: list[dict[str, Any]],
                calibration: list[dict[str, Any]],
                variance_factors: Mapping[str, Any] | None, *, max_iterations: int, tolerance: float,
                max_ratio: float) -> list[dict[str, Any]]:
    """Every check of a step as ``Check.to_dict()`` (see the module doc)."""
    checks = [convergence_check(step, lm, max_iterations, tolerance)]
    checks += prior_checks(step, calibration)
    checks += residual_checks(step, residual_estimates, bool(variance_factors))
    checks.append(observability_check(step, calibration, max_ratio))
    checks += variance_factor_checks(step, variance_factors)
    return [c.to_dict() for c in checks]
