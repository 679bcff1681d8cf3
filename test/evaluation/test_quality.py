"""Quality checks on synthetic step reports: each check passes on good figures, warns and fails
past its limits, and says why in words; the verdict folds them with the steps' own checks."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.errors import EXIT_QUALITY, QualityError
from kls_fusion.evaluation import quality as q

# ------------------------------------------------------------------------ robust loss


def _group(rms: list[float], n: int = 100, down: int = 0) -> dict:
    return {"n": n, "rms": rms, "mean": [0.0] * len(rms), "chi2_per_dof": float(np.mean(np.square(rms))),
            "downweighted": down}


def test_downweighted_share_of_step_6() -> None:
    res = {"gnss": _group([1.0, 1.0, 1.0], n=80, down=30), "plane": _group([2.4], n=5000, down=100),
           "gyro": _group([0.01, 0.01, 0.01])}
    checks = {c.name: c for c in q.robust_loss_checks("joint", res, huber=("gnss", "plane"))}
    assert set(checks) == {"joint.residuals.gnss_downweighted", "joint.residuals.plane_downweighted"}
    assert checks["joint.residuals.gnss_downweighted"].status == q.FAIL  # 30 of 80 = 37.5 %
    assert "30 of 80" in checks["joint.residuals.gnss_downweighted"].reason
    assert "lever arm" in checks["joint.residuals.gnss_downweighted"].reason
    assert checks["joint.residuals.plane_downweighted"].status == q.PASS  # 2 %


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
@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_robust_loss_checks_never_raise(n: int, down: int) -> None:
    checks = q.robust_loss_checks("gnss_imu", {"gnss": _group([1.0], n=n, down=down)})
    if n == 0:
        assert checks == []
        return
    (c,) = checks
    assert c.status in (q.PASS, q.WARN, q.FAIL)
    assert (c.status == q.FAIL) == (down / n > q.DOWNWEIGHTED_FAIL)


def test_check_dict_roundtrip() -> None:
    c = q.Check("a.b", q.WARN, "why", 1.5, 1.0)
    assert q.Check.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError):
        dataclasses.replace(c, status="ok")


def test_downweighted_share_only_for_a_huber_loss() -> None:
    # a Cauchy loss downweights every residual a little: its count says nothing about outliers
    res = {"plane": _group([1.0], n=387, down=387), "gnss": _group([1.0, 1.0, 1.0], n=80, down=40)}
    assert q.robust_loss_checks("joint", res, huber=()) == []
    assert [c.name for c in q.robust_loss_checks("joint", res, huber=("gnss",))] == ["joint.residuals.gnss_downweighted"]


def test_heading_sigma_of_the_final_trajectory() -> None:
    """A heading the data determine to 0.02 deg passes; 0.06 deg warns; 0.3 deg (a 30 s run whose
    GNSS errors and IMU noise leave the heading to a few tenths of a degree) fails with the reason."""
    rng = np.random.default_rng(1)
    good = q.heading_sigma_check("joint", 0.02 * (1 + 0.1 * rng.random(60)))
    assert good is not None and good.status == q.PASS
    assert q.heading_sigma_check("joint", np.full(60, 0.06)).status == q.WARN
    bad = q.heading_sigma_check("joint", np.r_[np.full(50, 0.3), np.full(10, np.nan)])
    assert bad.status == q.FAIL and bad.name == "joint.heading_sigma"
    assert "heading 1-sigma (deg; median over the run, max 0.3) 0.3, above the limit 0.08" in bad.reason
    assert bad.value == pytest.approx(0.3)
    assert q.heading_sigma_check("joint", np.full(5, np.nan)) is None
