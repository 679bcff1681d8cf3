"""Step 6 / step 3 ratios from two evaluation reports."""
from __future__ import annotations

import math

import pytest

from kls_fusion.evaluation.step_comparison import compare_steps, format_comparison


def _report(pos: float, heading: float, precision: float | None) -> dict:
    rep: dict = {"trajectory": {"position_3d": {"rmse": pos}, "heading_deg": {"rmse": heading}}}
    if precision is not None:
        rep["precision"] = {"stats": {"5-95": {"sd": precision}}}
    return rep


def test_ratios_of_the_figures_both_reports_carry() -> None:
    rows = compare_steps(_report(0.0145, 0.0027, 0.0029), _report(0.0281, 0.0786, None))
    assert [r["figure"] for r in rows] == ["position 3D RMSE", "heading RMSE"]  # no step-3 cloud: no precision row
    pos, head = rows
    assert pos["step3"] == pytest.approx(28.1) and pos["final"] == pytest.approx(14.5) and pos["unit"] == "mm"
    assert pos["ratio"] == pytest.approx(14.5 / 28.1) and pos["better"]
    assert head["ratio"] == pytest.approx(0.0027 / 0.0786)
    text = format_comparison(rows)
    assert "position 3D RMSE [mm]" in text and "0.52" in text and "not better" not in text


def test_a_worse_figure_is_flagged_and_a_zero_step3_gives_nan() -> None:
    rows = compare_steps(_report(0.02, 0.01, None), _report(0.01, 0.0, None))
    assert not rows[0]["better"] and rows[0]["ratio"] == pytest.approx(2.0)
    assert math.isnan(rows[1]["ratio"]) and not rows[1]["better"]
    assert "(not better)" in format_comparison(rows)
