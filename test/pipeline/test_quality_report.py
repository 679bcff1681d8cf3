"""The quality section in report.html and in the terminal summary."""
from __future__ import annotations

from pathlib import Path

import pytest

from kls_fusion.evaluation.quality import verdict
from kls_fusion.pipeline.report import Figures, render_html
from kls_fusion.pipeline.run_report import print_summary
from kls_fusion.types import FAIL, PASS, WARN, Check


def _quality() -> dict:
    return verdict([Check("gnss_imu.prior.l_gnss", FAIL, "lever arm <21> sigma & off"),
                    Check("agreement.kalman_gnss_imu.attitude", WARN, "heading differs 2.1 deg"),
                    Check("gnss_imu.convergence", PASS, "converged in 2 iterations")],
                   {"GNSS residual RMS E/N/U": "0.7 / 0.8 / 1.6 cm (83 fixes)"})


def test_the_page_leads_with_the_verdict_and_lists_every_check() -> None:
    page = render_html({"quality": _quality(), "notes": ["no LiDAR <points>"], "summary": {"l_gnss_mm": "1 +- 2"},
                        "inputs": {"imu": {"rate_hz": 400.0}}}, Figures())
    assert page.index("<h2>Quality</h2>") < page.index("<h2>Summary</h2>")
    assert "class='verdict q-fail'" in page and "FAIL: quality control failed" in page
    assert "(1 fail, 1 warn, 1 pass)" in page
    assert page.index("gnss_imu.prior.l_gnss") < page.index("agreement.kalman_gnss_imu.attitude") \
        < page.index("gnss_imu.convergence")  # the failed first
    assert "<td class='fail'>fail</td>" in page and "<td class='pass'>pass</td>" in page
    assert "lever arm &lt;21&gt; sigma &amp; off" in page and "<21>" not in page
    assert "0.7 / 0.8 / 1.6 cm (83 fixes)" in page
    assert "no LiDAR &lt;points&gt;" in page
    assert "<h2>quality</h2>" not in page and "<h2>notes</h2>" not in page  # not again as raw tables


@pytest.mark.parametrize("status", [PASS, WARN])
def test_banner_of_a_usable_run(status: str) -> None:
    page = render_html({"quality": verdict([Check("a", status, "why")])}, Figures())
    assert f"class='verdict q-{status}'" in page


def test_summary_prints_verdict_reasons_figures_and_notes(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    print_summary({"summary": {"imu_delay_ms": "1 +- 2"}, "timings_s": {"total": 1.0}, "quality": _quality(),
                   "notes": ["no LiDAR: steps 2-3"]}, tmp_path)
    err = capsys.readouterr().err
    assert "quality: FAIL (1 fail, 1 warn, 1 pass)" in err
    assert "fail: gnss_imu.prior.l_gnss: lever arm <21> sigma & off" in err
    assert "warn: agreement.kalman_gnss_imu.attitude" in err and "converged in 2" not in err
    assert "GNSS residual RMS E/N/U: 0.7 / 0.8 / 1.6 cm" in err
    assert "note: no LiDAR: steps 2-3" in err
