"""Variance inflation of correlated plane rows (estimation/precision/plane_correlation.py) on series
with a known autocorrelation."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.estimation.precision.plane_correlation import autocorrelation, inflation, plane_inflation


def _ar1(rng: np.random.Generator, n_groups: int, n_per: int, phi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """AR(1) series of coefficient phi per group (unit variance), shuffled, with times and groups."""
    x = np.empty((n_groups, n_per))
    x[:, 0] = rng.standard_normal(n_groups)
    for k in range(1, n_per):
        x[:, k] = phi * x[:, k - 1] + np.sqrt(1.0 - phi**2) * rng.standard_normal(n_groups)
    g = np.repeat(np.arange(n_groups), n_per)
    t = np.tile(np.arange(n_per, dtype=np.int64) * 10_000_000, n_groups) + g * 7
    order = rng.permutation(g.size)
    return x.ravel()[order], g[order], t[order]


@pytest.mark.parametrize("phi", [0.3, 0.6])
def test_inflation_of_an_ar1_series_is_its_long_run_variance_ratio(phi: float) -> None:
    """For AR(1), 1 + 2 sum_k phi^k = (1 + phi) / (1 - phi): the variance of a group mean over the
    independent-rows formula; measured on 60 groups of 400 rows in shuffled order (long groups: the
    estimate about each group's mean is biased low by ~(inflation / rows) per lag)."""
    rng = np.random.default_rng(3)
    r, g, t = _ar1(rng, 60, 400, phi)
    rho = autocorrelation(r, g, t)
    assert rho[0] == pytest.approx(phi, abs=0.05)
    assert inflation(r, g, t) == pytest.approx((1 + phi) / (1 - phi), rel=0.2)
    short = _ar1(rng, 400, 30, phi)  # short groups: a lower bound, well above 1
    assert 1.0 + phi < inflation(*short) < (1 + phi) / (1 - phi)


def test_white_rows_are_not_inflated_and_a_group_offset_does_not_count() -> None:
    """Independent rows: inflation ~1 (the positive sequence stops at the first lag <= 0); a constant
    offset per group (a plane's own fit takes it out) leaves that unchanged."""
    rng = np.random.default_rng(4)
    r, g, t = _ar1(rng, 300, 40, 0.0)
    r_off = r + 5.0 * rng.standard_normal(300)[g]
    assert 1.0 <= inflation(r, g, t) < 1.1
    assert inflation(r_off, g, t) == pytest.approx(inflation(r, g, t), abs=1e-9)


def test_plane_inflation_per_component_and_outliers_left_out() -> None:
    """Offset correlated, tilts white: only the offset is inflated; rows beyond k_sigma are left out;
    too few rows give (1, 1)."""
    rng = np.random.default_rng(5)
    r0, g, t = _ar1(rng, 40, 400, 0.5)
    rw = np.column_stack([r0, rng.standard_normal(r0.size), rng.standard_normal(r0.size)])
    rw[::97, 1] = 50.0
    f_off, f_tilt = plane_inflation(rw, g, t, k_sigma=5.0)
    assert f_off == pytest.approx(3.0, rel=0.2)
    assert 1.0 <= f_tilt < 1.15
    assert plane_inflation(rw[:10], g[:10], t[:10], k_sigma=5.0) == (1.0, 1.0)
