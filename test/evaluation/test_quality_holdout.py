"""GNSS hold-out cross-validation: which fixes are held out, the interpolation of the kept ones,
the RMSE figures at the held-out epochs and the check on them, on synthetic fixes with known truth."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kls_fusion.errors import ConfigError
from kls_fusion.estimation.inertial.preprocess import GnssEpochs
from kls_fusion.evaluation import holdout as h
from kls_fusion.types import FAIL, PASS, WARN

RATE_NS = 142_857_143  # 7 Hz


def _truth(t_s: np.ndarray) -> np.ndarray:
    """A smooth antenna path (m): a car turning at 10 m/s, gently climbing."""
    return np.stack([40 * np.sin(t_s / 4), 40 * (1 - np.cos(t_s / 4)), 0.05 * t_s], axis=1)


def _epochs(n: int = 85, noise: float = 0.01, seed: int = 0) -> tuple[GnssEpochs, np.ndarray]:
    t = np.arange(n, dtype=np.int64) * RATE_NS + 1_700_000_000_000_000_000
    truth = _truth((t - t[0]) * 1e-9)
    enu = truth + np.random.default_rng(seed).normal(size=(n, 3)) * noise
    cov = np.broadcast_to(np.diag([noise**2, noise**2, (2 * noise) ** 2]), (n, 3, 3)).copy()
    keep = np.ones(n, dtype=bool)
    keep[10] = False  # a rejected fix is not "used": it is neither held out nor interpolated
    weight = np.ones(n)
    weight[20] = 0.0
    ep = GnssEpochs(t, enu, cov, np.full(n, 3, dtype=np.int8), weight, keep, {"used": n - 2})
    return ep, truth


def test_every_kth_used_fix_is_held_out() -> None:
    ep, _ = _epochs()
    held = h.holdout_mask(ep.keep, ep.weight, ep.t_ns, 5)
    used = np.flatnonzero(ep.keep & (ep.weight > 0))
    assert np.array_equal(np.flatnonzero(held), used[4:-1:5])
    assert not held[used[0]] and not held[used[-1]] and not held[10] and not held[20]
    # the order is by time, whatever the array order
    perm = np.random.default_rng(1).permutation(len(ep))
    held_p = h.holdout_mask(ep.keep[perm], ep.weight[perm], ep.t_ns[perm], 5)
    assert np.array_equal(np.sort(ep.t_ns[perm][held_p]), ep.t_ns[held])
    for bad in (1, 0, -3):
        with pytest.raises(ConfigError, match="holdout"):
            h.holdout_mask(ep.keep, ep.weight, ep.t_ns, bad)


def test_apply_holdout_returns_a_modified_copy() -> None:
    ep, _ = _epochs()
    new, held = h.apply_holdout(ep, 4)
    assert ep.keep.sum() == len(ep) - 1  # the input is untouched
    assert new.keep.sum() == ep.keep.sum() - len(held)
    assert len(held) == len(np.flatnonzero(ep.keep & (ep.weight > 0))[3:-1:4])
    assert not np.any(np.isin(held.kept_t_ns, held.t_ns))
    assert np.all(np.diff(held.kept_t_ns) > 0)
    assert new.report["held_out"] == len(held) and new.report["held_out_every"] == 4
    assert np.array_equal(new.enu, ep.enu) and new.cov is ep.cov


def test_cubic_interpolation_of_the_kept_fixes() -> None:
    t = np.arange(0, 30) * RATE_NS
    cubic = np.stack([1 + 2 * (t * 1e-9) ** 3, -(t * 1e-9) ** 2, t * 1e-9], axis=1)
    q = np.array([t[0], t[3] + 5_000_000, t[-1], t[-1] + 1, t[0] - 1])
    out = h.interpolate_fixes(t, cubic, q)
    x = q[:3] * 1e-9
    assert np.allclose(out[:3], np.stack([1 + 2 * x**3, -(x**2), x], axis=1), atol=1e-9)  # a cubic is reproduced
    assert np.all(np.isnan(out[3:]))
    assert np.all(np.isnan(h.interpolate_fixes(t[:3], cubic[:3], q)))  # too few fixes


def test_holdout_figures_and_ratio_against_known_errors() -> None:
    ep, truth = _epochs(noise=0.01)
    _, held = h.apply_holdout(ep, 5)
    sel = np.isin(ep.t_ns, held.t_ns)
    good = truth[sel] + np.array([0.003, 0.0, 0.004])  # a trajectory 5 mm off the truth
    bad = truth[sel] + np.array([0.0, 0.2, 0.0])  # 20 cm north
    rep = h.holdout_report(held, {"gnss_imu": good, "joint": bad})
    assert rep["held_out"] == rep["evaluated"] == len(held) and rep["every"] == 5
    err_fix = held.enu - truth[sel]
    g = rep["steps"]["gnss_imu"]
    expect = np.sqrt(np.mean(np.sum((good - held.enu) ** 2, axis=1)))
    assert g["3d_m"] == pytest.approx(expect)
    assert g["horizontal_m"] == pytest.approx(np.sqrt(np.mean(np.sum((good - held.enu)[:, :2] ** 2, axis=1))))
    # the fixes' own noise dominates both figures: the reported RMSE is close to it
    assert g["3d_m"] == pytest.approx(np.sqrt(np.mean(np.sum(err_fix**2, axis=1))), rel=0.35)
    assert rep["fix_sigma_m"]["horizontal_m"] == pytest.approx(0.01 * np.sqrt(2))
    assert rep["interpolation"]["3d_m"] > 0.0
    assert g["ratio_3d"] == pytest.approx(g["3d_m"] / rep["interpolation"]["3d_m"])
    assert rep["steps"]["joint"]["horizontal_m"] == pytest.approx(0.2, abs=0.02)
    (c,) = h.holdout_checks(rep, "joint")
    assert c.status == FAIL and c.value > h.HOLDOUT_FAIL_RATIO and "held-out" in c.reason
    assert h.holdout_checks(rep, "gnss_imu")[0].status in (PASS, WARN)
    assert h.holdout_checks(rep, "kalman") == []


def test_holdout_check_limits() -> None:
    base = {"n": 10, "horizontal_m": 0.01, "vertical_m": 0.02, "3d_m": 0.0224}

    def rep(ratio: float) -> dict:
        return {"interpolation": base, "steps": {"joint": dict(base, ratio_3d=ratio)}}

    assert h.holdout_checks(rep(0.8), "joint")[0].status == PASS
    assert h.holdout_checks(rep(1.5), "joint")[0].status == WARN
    assert h.holdout_checks(rep(3.5), "joint")[0].status == FAIL
    assert h.holdout_checks(rep(float("nan")), "joint")[0].status == FAIL


def test_epochs_outside_the_kept_span_or_the_trajectory_are_left_out() -> None:
    ep, truth = _epochs()
    _, held = h.apply_holdout(ep, 3)
    ant = truth[np.isin(ep.t_ns, held.t_ns)].copy()
    ant[:2] = np.nan  # the trajectory does not reach the first two
    rep = h.holdout_report(held, {"gnss_imu": ant})
    assert rep["evaluated"] == len(held) - 2 == rep["steps"]["gnss_imu"]["n"] == rep["interpolation"]["n"]


@settings(max_examples=40, deadline=None)
@given(st.integers(4, 200), st.integers(2, 12), st.integers(0, 2**31 - 1))
def test_holdout_never_holds_the_ends_and_counts_add_up(n: int, every: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    keep = rng.random(n) > 0.2
    weight = np.where(rng.random(n) > 0.1, 1.0, 0.0)
    t = np.sort(rng.choice(10**12, size=n, replace=False)).astype(np.int64)
    held = h.holdout_mask(keep, weight, t, every)
    used = np.flatnonzero(keep & (weight > 0))
    assert not np.any(held & ~(keep & (weight > 0)))
    if len(used) >= 3:
        assert not held[used[0]] and not held[used[-1]]
        assert held.sum() == len(range(every - 1, len(used) - 1, every))
    else:
        assert not held.any()
