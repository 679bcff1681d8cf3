"""The processing report renders as one self-contained page, also in a real headless browser."""
from __future__ import annotations

import base64
import shutil
import subprocess

import numpy as np
import pytest

from kls_fusion.pipeline.report import Figures, render_html

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _page() -> str:
    figs = Figures()
    t = np.linspace(0.0, 10.0, 200)
    figs.trajectory_topview(np.c_[np.cos(t), np.sin(t)] * 20, np.random.default_rng(0).normal(size=(500, 2)) * 10, t[:1].repeat(500))
    figs.gnss(t, np.repeat([3, 2, 0, 3], 50), None)
    figs.series("Gyroscope bias", t, np.c_[t, -t, 0 * t], ["x", "y", "z"], "deg/h", sigma=np.ones((200, 3)))
    report = {"summary": {"imu_delay_ms": "3.0 +- 0.1"}, "warnings": ["a <warning> & more"],
              "timings_s": {"load": 1.0, "kalman": 0.0}, "reused_steps": ["kalman"], "inputs": {"imu": {"rate_hz": 400.0}}}
    return render_html(report, figs)


def test_page_is_self_contained_and_escaped() -> None:
    page = _page()
    assert page.count("data:image/png;base64,") == 3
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
