"""Quality checks on synthetic step reports: each check passes on good figures, warns and fails
past its limits, and says why in words; the verdict folds them with the steps' own checks."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.config import Config, replace
from kls_fusion.errors import EXIT_QUALITY, QualityError
from kls_fusion.evaluation import quality as q


def _history(costs: list[float]) -> list[dict]:
    return [{"iteration": i, "cost": c} for i, c in enumerate(costs)]


# ------------------------------------------------------------------------ convergence


def test_convergence_still_falling_at_max_iterations_fails() -> None:
    conv = {"reason": "max_iterations", "iterations": 20, "converged": False,
            "history": _history([1000.0, 500.0, 400.0, 399.0])}  # last step -0.25 %
    (c,) = q.convergence_checks("gnss_imu", conv)
    assert c.status == q.FAIL and c.name == "gnss_imu.convergence"
    assert "max_iterations (20)" in c.reason and "still falling" in c.reason and "solver.max_iterations" in c.reason
    assert c.value == pytest.approx(1.0 / 400.0)


def test_convergence_settled_at_max_iterations_warns_and_converged_passes() -> None:
    settled = {"reason": "max_iterations", "iterations": 20, "history": _history([1000.0, 400.0, 400.0 - 4e-3])}
    assert q.convergence_checks("joint", settled)[0].status == q.WARN
    ok = {"reason": "relative_decrease_below_tolerance", "iterations": 4, "converged": True,
          "history": _history([1000.0, 400.0, 399.9999])}
    (c,) = q.convergence_checks("joint", ok)
    assert c.status == q.PASS and "step 6" in c.reason and "4 iterations" in c.reason
    stuck = {"reason": "no_decrease", "iterations": 3, "converged": False, "history": _history([5.0, 5.0])}
    assert q.convergence_checks("gnss_imu", stuck)[0].status == q.WARN
    assert q.convergence_checks("gnss_imu", None) == []


# ------------------------------------------------------------------------ residuals


def _group(rms: list[float], n: int = 100, down: int = 0) -> dict:
    return {"n": n, "rms": rms, "mean": [0.0] * len(rms), "chi2_per_dof": float(np.mean(np.square(rms))),
            "downweighted": down}


@pytest.mark.parametrize(("rms", "status"), [([0.9, 1.1, 1.0], q.PASS), ([0.9, 2.5, 1.0], q.WARN),
                                             ([0.9, 1.0, 13.9], q.FAIL), ([np.nan, 1.0, 1.0], q.FAIL)])
def test_normalized_residuals_per_group(rms: list[float], status: str) -> None:
    checks = {c.name: c for c in q.residual_checks("gnss_imu", {"gnss": _group(rms), "jerk_prior": _group([50.0])})}
    c = checks["gnss_imu.residuals.gnss"]
    assert c.status == status
    assert "jerk_prior" not in " ".join(checks)  # a motion prior is not a sensor
    if status != q.PASS:
        assert "lever arm" in c.reason and "time offset" in c.reason


def test_residual_groups_of_step_6_and_downweighted_share() -> None:
    res = {"gnss": _group([1.0, 1.0, 1.0], n=80, down=30), "plane": _group([2.4], n=5000, down=100),
           "gyro": _group([0.01, 0.01, 0.01]), "accel_bias_random_walk": _group([4.0, 0.1, 0.1], n=12)}
    checks = {c.name: c for c in q.residual_checks("joint", res, huber=("gnss", "plane"))}
    assert checks["joint.residuals.gnss"].status == q.PASS
    assert checks["joint.residuals.gnss_downweighted"].status == q.FAIL  # 30 of 80 = 37.5 %
    assert "30 of 80" in checks["joint.residuals.gnss_downweighted"].reason
    assert checks["joint.residuals.plane"].status == q.WARN
    assert checks["joint.residuals.plane_downweighted"].status == q.PASS  # 2 %
    assert checks["joint.residuals.gyro"].status == q.PASS
    c = checks["joint.residuals.accel_bias_random_walk"]
    assert c.status == q.FAIL and "imu.accel_bias_random_walk" in c.reason


# ------------------------------------------------------------------------ priors


def _calibration(cfg: Config, **changes: object) -> dict:
    ex, imu = cfg.extrinsics, cfg.imu
    cal = {"l_gnss_m": list(ex.l_gnss), "l_gnss_sigma_m": [0.004] * 3, "imu_delay_s": imu.delay_s,
           "imu_delay_sigma_s": 0.003, "gyro_scale_ppm": [0.0] * 3, "gyro_scale_sigma_ppm": [900.0] * 3,
           "accel_scale_ppm": [0.0] * 3, "accel_scale_sigma_ppm": [900.0] * 3,
           "gyro_bias": [[0.0, 0.0, 0.0]] * 4, "gyro_bias_sigma": [[1e-3] * 3] * 4,
           "accel_bias": [[0.0, 0.0, 0.0]] * 4, "accel_bias_sigma": [[1e-2] * 3] * 4}
    cal.update(changes)
    return cal


def test_calibration_within_the_prior_passes() -> None:
    cfg = Config()
    checks = q.prior_checks("gnss_imu", _calibration(cfg), q.calibration_priors(cfg))
    assert {c.name for c in checks} == {f"gnss_imu.prior.{k}" for k in (
        "l_gnss", "imu_delay", "gyro_scale", "accel_scale", "gyro_bias", "accel_bias")}
    assert all(c.status == q.PASS for c in checks)


@pytest.mark.parametrize(("offset_sigma", "status"), [(2.0, q.PASS), (4.0, q.WARN), (6.0, q.FAIL)])
def test_lever_arm_against_its_prior(offset_sigma: float, status: str) -> None:
    cfg = replace(Config(), extrinsics={"l_gnss": [0.3, 0.07, 0.32], "l_gnss_sigma": 0.01})
    est = [0.3 - offset_sigma * 0.01, 0.07, 0.32]
    (c,) = [c for c in q.prior_checks("gnss_imu", _calibration(cfg, l_gnss_m=est), q.calibration_priors(cfg))
            if c.name == "gnss_imu.prior.l_gnss"]
    assert c.status == status and c.value == pytest.approx(offset_sigma)
    assert "in x" in c.reason and "mm" in c.reason
    if status == q.FAIL:
        assert "extrinsics.l_gnss" in c.reason and "likely wrong" in c.reason


def test_prior_of_each_calibration_parameter() -> None:
    cfg = replace(Config(), imu={"delay_s": 0.002, "delay_sigma_s": 0.01, "gyro_scale_prior_ppm": [100.0, 0.0, 0.0],
                                 "gyro_scale_prior_sigma_ppm": [50.0, 50.0, 50.0], "gyro_turn_on_bias_sigma": 1e-3},
                  extrinsics={"l_scanner": [0.0, 0.0, 0.1], "l_scanner_sigma": 0.005,
                              "boresight_rpy_deg": [0.0, 0.0, 0.0], "boresight_sigma_deg": 0.5})
    cal = _calibration(cfg, imu_delay_s=0.002 - 0.178, gyro_scale_ppm=[100.0, 0.0, -300.0],
                       gyro_bias=[[0.0, 4e-3, 0.0]] * 3, l_scanner_m=[0.0, 0.0, 0.1 + 0.02],
                       l_scanner_sigma_m=[0.001] * 3, boresight_rpy_deg=[0.0, 2.0, 0.0],
                       boresight_sigma_deg=[0.01] * 3)
    checks = {c.name: c for c in q.prior_checks("joint", cal, q.calibration_priors(cfg))}
    assert checks["joint.prior.imu_delay"].status == q.FAIL
    assert checks["joint.prior.imu_delay"].value == pytest.approx(17.8)
    assert "-176 ms" in checks["joint.prior.imu_delay"].reason
    assert checks["joint.prior.gyro_scale"].status == q.FAIL and "in z" in checks["joint.prior.gyro_scale"].reason
    assert checks["joint.prior.gyro_bias"].value == pytest.approx(4.0)
    assert checks["joint.prior.gyro_bias"].status == q.WARN
    assert checks["joint.prior.l_scanner"].status == q.WARN  # 4 sigma
    assert checks["joint.prior.boresight_rpy"].status == q.WARN and "pitch" in checks["joint.prior.boresight_rpy"].reason


def test_fixed_parameters_are_not_judged() -> None:
    cfg = replace(Config(), extrinsics={"estimate_l_gnss": False}, imu={"estimate_delay": False, "estimate_scale": False})
    cal = _calibration(cfg, l_gnss_m=[9.0, 9.0, 9.0], l_gnss_sigma_m=None, imu_delay_s=1.0)
    names = {c.name for c in q.prior_checks("gnss_imu", cal, q.calibration_priors(cfg))}
    assert names == {"gnss_imu.prior.gyro_bias", "gnss_imu.prior.accel_bias"}


# ------------------------------------------------------------------------ GNSS against covariances


def test_gnss_residuals_against_reported_covariances() -> None:
    rng = np.random.default_rng(4)
    n = 400
    sig = np.array([0.01, 0.012, 0.02])
    cov = np.broadcast_to(np.diag(sig**2), (n, 3, 3))
    good = rng.normal(size=(n, 3)) * sig
    c = q.gnss_covariance_check("gnss_imu", good, cov)
    assert c is not None and c.status == q.PASS and c.value < 0.01
    assert q.gnss_covariance_check("gnss_imu", 3 * good, cov).status == q.FAIL  # covariances 3x optimistic
    few = good.copy()
    few[:30] += 0.2  # 7.5 % outliers
    c = q.gnss_covariance_check("gnss_imu", few, cov)
    assert c.status == q.WARN and "of 400 fixes outside" in c.reason and 0.07 <= c.value <= 0.09
    assert q.gnss_covariance_check("gnss_imu", np.full((3, 3), np.nan), cov[:3]) is None


# ------------------------------------------------------------------------ agreement


def test_agreement_of_two_steps() -> None:
    rng = np.random.default_rng(1)
    sigma = np.full((200, 3), 0.02)
    close = rng.normal(size=(200, 3)) * 0.02
    c = q.agreement_check("agreement.kalman_gnss_imu.position", "step 2", "step 3", "positions", close, sigma,
                          scale=100.0, unit="cm")
    assert c is not None and c.status == q.PASS and 0.8 < c.value < 1.2
    off = close + np.array([0.0, 0.15, 0.0])  # 7.5 sigma north
    c = q.agreement_check("agreement.x", "step 2", "step 3", "positions", off, sigma, scale=100.0, unit="cm")
    assert c.status == q.FAIL and "step 2 and step 3 positions" in c.reason
    assert q.agreement_check("a", "x", "y", "z", off, 0 * sigma, scale=1.0, unit="m") is None


# ------------------------------------------------------------------------ Kalman filter


def test_checks_of_other_parts_are_folded_in() -> None:
    theirs = q.Check("kalman.alignment", q.FAIL, "heading ambiguous").to_dict()
    report = {"kalman": {"stats": {"checks": [theirs, {"check": "x"}, {"check": "y", "status": "bad", "reason": "?"}]}},
              "joint": {"checks": [q.Check("joint.planes", q.WARN, "few planes").to_dict()]},
              "quality": {"checks": [q.Check("old", q.FAIL, "from an earlier verdict").to_dict()]}}
    found = q.collect_checks(report)
    assert [c.name for c in found] == ["kalman.alignment", "joint.planes"]
    mine = [q.Check("kalman.alignment", q.PASS, "generic"), q.Check("gnss_imu.convergence", q.PASS, "ok")]
    merged = {c.name: c for c in q.merge_checks(mine, found)}
    assert merged["kalman.alignment"].reason == "heading ambiguous" and len(merged) == 3
    v = q.verdict(merged.values(), {"GNSS residual RMS": "1 cm"})
    assert v["status"] == q.FAIL and v["counts"] == {q.PASS: 1, q.WARN: 1, q.FAIL: 1}
    assert v["summary"] == "fail: kalman.alignment" and v["checks"][0]["check"] == "kalman.alignment"
    text = q.format_verdict(v)
    assert text.startswith("quality: FAIL (1 fail, 1 warn, 1 pass)")
    assert "fail: kalman.alignment: heading ambiguous" in text and "GNSS residual RMS: 1 cm" in text


def test_a_failed_verdict_raises_unless_accepted() -> None:
    v = q.verdict([q.Check("gnss_imu.prior.l_gnss", q.FAIL, "21 prior sigma"), q.Check("b", q.WARN, "w")])
    with pytest.raises(QualityError) as info:
        q.require_acceptable(v, accept=False, out="/tmp/out")
    assert info.value.exit_code == EXIT_QUALITY == 3
    assert "gnss_imu.prior.l_gnss" in str(info.value) and "--accept-quality" in str(info.value)
    q.require_acceptable(v, accept=True)
    q.require_acceptable(q.verdict([q.Check("b", q.WARN, "w")]), accept=False)
    q.require_acceptable(q.verdict([]), accept=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=1, max_size=3),
       st.integers(0, 10_000), st.integers(0, 10_000))
def test_residual_checks_never_raise_and_nan_fails(rms: list[float], n: int, down: int) -> None:
    checks = q.residual_checks("gnss_imu", {"gnss": _group(rms, n=n, down=down)})
    if n == 0:
        assert checks == []
        return
    c = checks[0]
    assert c.status in (q.PASS, q.WARN, q.FAIL)
    if not np.all(np.isfinite(rms)):
        assert c.status == q.FAIL


def test_check_dict_roundtrip() -> None:
    c = q.Check("a.b", q.WARN, "why", 1.5, 1.0)
    assert q.Check.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError):
        dataclasses.replace(c, status="ok")


def test_downweighted_share_only_for_a_huber_loss() -> None:
    # a Cauchy loss downweights every residual a little: its count says nothing about outliers
    res = {"plane": _group([1.0], n=387, down=387), "gnss": _group([1.0, 1.0, 1.0], n=80, down=40)}
    names = {c.name for c in q.residual_checks("joint", res, huber=())}
    assert names == {"joint.residuals.plane", "joint.residuals.gnss"}
