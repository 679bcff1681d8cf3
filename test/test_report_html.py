"""The processing report renders as one self-contained page, also in a real headless browser."""
from __future__ import annotations

import base64
import shutil
import subprocess

import numpy as np
import pytest

from kls_fusion.pipeline.report import Figures, calibration_rows, render_html

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _page() -> str:
    figs = Figures()
    t = np.linspace(0.0, 10.0, 200)
    figs.trajectory_topview(np.c_[np.cos(t), np.sin(t)] * 20, np.random.default_rng(0).normal(size=(500, 2)) * 10, t[:1].repeat(500))
    figs.gnss(t, np.repeat([3, 2, 0, 3], 50), np.c_[np.sin(t), np.cos(t), 0 * t][::2] * 0.01, t[::2])
    figs.series("Gyroscope bias", t, np.c_[t, -t, 0 * t], ["x", "y", "z"], "deg/h", sigma=np.ones((200, 3)))
    ramp = np.c_[1 + 0 * t, 1 + 0 * t, 2 + t / 10] * 0.01
    figs.sigma_over_time(t, ramp, ramp)
    figs.step_separation(t, ramp * np.sin(t)[:, None], ramp, ramp, ramp)
    calibration = {"imu_delay_s": 0.0031, "imu_delay_sigma_s": 0.0001, "l_gnss_m": [0.1, 0.06, 0.3],
                   "l_gnss_sigma_m": [0.001, 0.002, 0.05],
                   "observability": {"parameters": [
                       {"parameter": "imu_delay", "axis": "", "sigma_prior": 0.005, "sigma_ratio": 0.02, "observable": True},
                       {"parameter": "l_gnss", "axis": "z", "sigma_prior": 0.05, "sigma_ratio": 1.0, "observable": False}]}}
    rows = calibration_rows(calibration, {"imu_delay": [0.0], "l_gnss": [100.0, 60.0, 320.0]})
    report = {"software": "kls_fusion 0.1.0 (commit 0123456789ab)", "summary": {"imu_delay_ms": "3.0 +- 0.1"},
              "warnings": ["a <warning> & more"], "calibration_vs_prior": rows,
              "cloud": {"cloud.laz": {"points": 10, "coordinates": {"crs": "EPSG:25832", "height": "ellipsoidal height",
                                                                    "name": "ETRS89 / UTM zone 32N"}}},
              "quality": {"status": "warn", "counts": {"warn": 1, "pass": 3},
                          "checks": [{"status": "warn", "check": "joint.observability", "reason": "l_gnss.z held"}]},
              "run": {"status": "complete", "bag": "/data/car"},
              "timings_s": {"load": 1.0, "kalman": 0.0}, "reused_steps": ["kalman"], "inputs": {"imu": {"rate_hz": 400.0}}}
    return render_html(report, figs)


def test_calibration_rows_have_units_priors_and_observability() -> None:
    page = _page()
    rows = calibration_rows({"imu_delay_s": 0.0031, "imu_delay_sigma_s": 0.0001, "observability": {"parameters": [
        {"parameter": "imu_delay", "axis": "", "sigma_prior": 0.005, "sigma_ratio": 0.02, "observable": True}]}},
        {"imu_delay": [1.0]})
    assert rows == [{"parameter": "imu_delay", "unit": "ms", "prior": 1.0, "prior_sigma": 5.0, "estimate": 3.1,
                     "sigma": 0.1, "change_in_prior_sigmas": pytest.approx(0.42), "sigma_ratio": 0.02,
                     "observable": True}]
    assert "Calibration against its prior" in page and "no (held at the prior)" in page and "<td>mm</td>" in page
    assert "commit 0123456789ab" in page and "Output coordinates" in page and "ellipsoidal height" in page


def test_page_is_self_contained_and_escaped() -> None:
    page = _page()
    assert page.count("data:image/png;base64,") == 5
    assert "<warning>" not in page and "&lt;warning&gt;" in page
    assert "reused (--resume)" in page
    assert "src='http" not in page and 'src="http' not in page
    png = page.split("data:image/png;base64,")[1].split("'")[0]
    assert base64.b64decode(png)[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium(tmp_path) -> None:
    html = tmp_path / "report.html"
    html.write_text(_page())
    shot = tmp_path / "shot.png"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1100,1600", f"--screenshot={shot}",
           html.as_uri()]
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    # a rendered page with figures is far from blank: the screenshot must carry real content
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[0] >= 1000 and img.std() > 0.05
    # every figure is laid out with its real size: the full page is long, and a screenshot of its
    # whole height shows content (plots) down to the calibration table's figures
    full = tmp_path / "full.png"
    subprocess.run(cmd[:-3] + ["--window-size=1100,6000", f"--screenshot={full}", html.as_uri()], check=True,
                   timeout=120, capture_output=True)
    tall = mpimg.imread(full)
    rows = np.flatnonzero(tall[:, :, :3].std(axis=(1, 2)) > 0.02)
    assert rows.max() > 3000  # five figures of ~300-700 px below the header and tables
