"""The GNSS datum of a simulated run: weighted mean of the fixed epochs' errors, and errors about it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kls_fusion.errors import DataError
from kls_fusion.evaluation.gnss_datum import about_datum_summary, format_datum_lines, gnss_datum, read_gnss_datum

T0 = 1_718_000_000_000_000_000


def _epochs(n: int = 700, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t_ns = T0 + np.arange(n, dtype=np.int64) * 142_857_143
    sigma = np.tile([0.015, 0.015, 0.03], (n, 1)) * rng.uniform(0.85, 1.15, (n, 1))
    error = np.array([0.004, -0.006, 0.012]) + rng.normal(0.0, 1.0, (n, 3)) * sigma
    floating = np.zeros(n, dtype=bool)
    floating[100:150] = True
    error[100:150] += [0.3, -0.2, 0.5]  # float epochs are far off: they must not enter the datum
    published = np.ones(n, dtype=bool)
    published[300:400] = False
    error[300:400] = 1.0  # inside an outage: never received
    return {"t_ns": t_ns, "error_enu": error, "sigma": sigma, "floating": floating, "published": published}


def _expected(ep: dict[str, np.ndarray], use: np.ndarray) -> np.ndarray:
    w = 1.0 / ep["sigma"][use] ** 2
    return (w * ep["error_enu"][use]).sum(0) / w.sum(0)


def test_weighted_mean_of_the_fixed_published_epochs_inside_the_span(tmp_path: Path) -> None:
    ep = _epochs()
    d = gnss_datum(*(ep[k] for k in ("t_ns", "error_enu", "sigma", "floating", "published")),
                   int(ep["t_ns"][0]), int(ep["t_ns"][-1]))  # fmt: skip
    use = ep["published"] & ~ep["floating"]
    assert d.n_epochs == int(use.sum()) == 550
    np.testing.assert_allclose(d.offset, _expected(ep, use), atol=1e-15)
    # the weighted mean recovers the common offset to its standard error
    se = np.array([0.015, 0.015, 0.03]) / np.sqrt(d.n_epochs)
    assert np.all(np.abs(d.offset - [0.004, -0.006, 0.012]) < 4 * se)
    # only the epochs inside the evaluated span
    np.savez(tmp_path / "gnss.npz", antenna_enu=np.zeros((len(ep["t_ns"]), 3)), **ep)
    part = read_gnss_datum(tmp_path / "gnss.npz", int(ep["t_ns"][400]), int(ep["t_ns"][599]))
    span = np.zeros(len(use), dtype=bool)
    span[400:600] = True
    assert part.n_epochs == 200
    np.testing.assert_allclose(part.offset, _expected(ep, use & span), atol=1e-15)


def test_errors_about_the_datum() -> None:
    ep = _epochs()
    d = gnss_datum(*(ep[k] for k in ("t_ns", "error_enu", "sigma", "floating", "published")), 0, 2**62)
    rng = np.random.default_rng(3)
    shake = rng.normal(0.0, 0.002, (500, 3))
    s = about_datum_summary(d.offset + shake, d)
    assert s["position_3d_rmse_m"] == pytest.approx(np.sqrt(np.mean(np.sum(shake**2, axis=1))))
    np.testing.assert_allclose(s["position_enu_rmse_m"], np.sqrt(np.mean(shake**2, axis=0)))
    assert s["offset_3d_m"] == pytest.approx(np.linalg.norm(d.offset))
    text = format_datum_lines(s)
    assert "GNSS datum" in text and f"{1e3 * s['position_3d_rmse_m']:.1f} mm" in text


def test_no_fixed_epoch_or_missing_keys_are_data_errors(tmp_path: Path) -> None:
    ep = _epochs()
    with pytest.raises(DataError, match="no fixed GNSS epoch between"):
        gnss_datum(*(ep[k] for k in ("t_ns", "error_enu", "sigma", "floating", "published")),
                   int(ep["t_ns"][100]), int(ep["t_ns"][149]))  # only float epochs
    np.savez(tmp_path / "gnss.npz", t_ns=ep["t_ns"], error_enu=ep["error_enu"])
    with pytest.raises(DataError, match=r"gnss\.npz: not a simulator GNSS truth file \(missing sigma"):
        read_gnss_datum(tmp_path / "gnss.npz", 0, 2**62)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match=r"bad\.npz: cannot read the GNSS truth"):
        read_gnss_datum(tmp_path / "bad.npz", 0, 2**62)
