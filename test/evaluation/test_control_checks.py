"""Quality checks of the ground control: unmatched items are named, a survey offset beyond 3 sigma warns,
and check surfaces are graded against the larger of the control residuals and their survey sigma."""
from __future__ import annotations

from kls_fusion.evaluation.quality import control_checks


def _used(mean: float, offset_sigmas: float = 0.0) -> dict[str, float | int | str]:
    return {"features": 40, "mean_m": mean, "rms_m": abs(mean) + 1e-3, "sigma_m": 0.003,
            "survey_offset_normalized": offset_sigmas, "status": "used"}


def _check(mean: float) -> dict[str, float | int | str]:
    return {"features": 12, "mean_m": mean, "rms_m": abs(mean) + 1e-3, "sigma_m": 0.003, "status": "evaluated"}


def _by_name(checks):  # type: ignore[no-untyped-def]
    return {c.name: c for c in checks}


def test_agreeing_check_surfaces_pass() -> None:
    c = _by_name(control_checks({"a": _used(0.002), "b": _used(-0.002)}, {"k": _check(0.004)}))
    assert c["control.unmatched"].status == "pass"
    assert c["control.survey_offsets"].status == "pass"
    assert c["control.check_agreement"].status == "pass" and abs(c["control.check_agreement"].value - 4 / 3) < 1e-9


def test_disagreement_unmatched_items_and_survey_blunders_are_reported() -> None:
    per = {"a": _used(0.001, 4.2), "b": _used(-0.001), "far": {"features": 0, "status": "unmatched"}}
    c = _by_name(control_checks(per, {"k": _check(0.006), "gone": {"features": 0}}))
    assert c["control.unmatched"].status == "warn" and "far, gone" in c["control.unmatched"].reason
    assert c["control.survey_offsets"].status == "warn" and "a" in c["control.survey_offsets"].reason
    assert c["control.check_agreement"].status == "warn"  # 6 mm over 3 mm
    c = _by_name(control_checks({"a": _used(0.001)}, {"k": _check(0.02)}))
    assert c["control.check_agreement"].status == "fail"
    assert "control.check_agreement" not in _by_name(control_checks({"a": _used(0.001)}, {}))
