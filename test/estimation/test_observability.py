"""Calibration only of what the data observe (estimation/precision/observability.py), the held estimate's
covariance, and the step checks (estimation/precision/step_checks.py), on the analytic GNSS/IMU truth of
gnss_imu_truth.py: an 8 s car run with the head turning about the imu z axis, so the horizontal
GNSS lever arm rotates with it (observed to ~1 cm) while the antenna height does not (its
posterior sigma ~0.98 of the 5 cm prior)."""
from __future__ import annotations

import numpy as np
import pytest

from kls_fusion.config import Config, replace  # noqa: E402
from kls_fusion.estimation.precision import step_checks  # noqa: E402
from kls_fusion.estimation.precision.observability import CalibrationPrior, HeldPosterior, screen  # noqa: E402
from kls_fusion.estimation.solver import covariance as cov_mod  # noqa: E402
from kls_fusion.estimation.steps.gnss_imu import adjust_gnss_imu  # noqa: E402
from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init  # noqa: E402
from kls_fusion.types import Check  # noqa: E402


def _cfg(l_prior, ratio=0.7, **solver):
    return replace(Config(), extrinsics={"l_gnss": list(map(float, l_prior))},
                   solver={"observable_max_sigma_ratio": ratio, **solver}, gnss={"correlated.fraction": 0.0})


def _entry(rep, name, axis):
    return next(e for e in rep["calibration"]["observability"]["parameters"]
                if e["parameter"] == name and e["axis"] == axis)


@pytest.fixture(scope="module")
def tilt_biased():
    """True lever = prior; the GNSS fixes carry an unmodelled error that looks like a 6 cm higher
    antenna through the vehicle's roll and pitch only (R(t) [0, 0, 0.06] minus its vertical part):
    the data see the antenna height through that signal and nothing else."""
    ds = make_dataset(8.0, 400.0, 7.0, seed=3)
    t = ds.seconds(ds.epochs.t_ns)
    dz = ds.truth.rotation(t) @ np.array([0.0, 0.0, 0.06])
    dz[:, 2] -= 0.06
    ds.epochs.enu[:] += dz
    init = perturbed_init(ds)
    held = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds.l_gnss), ds.frame, init)
    free = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds.l_gnss, ratio=0.0), ds.frame, init)
    return ds, held, free


def test_barely_observable_antenna_height_stays_at_its_correct_prior(tilt_biased) -> None:
    ds, held, free = tilt_biased
    rep = held.to_report()
    z = _entry(rep, "l_gnss", "z")
    assert not z["observable"] and z["sigma_ratio"] > 0.7 and z["held_at_prior"]
    assert rep["calibration"]["l_gnss_observable"][2] is False
    assert "l_gnss.z" in rep["calibration"]["observability"]["not_observable"]
    # held: exactly the prior, with the prior's sigma; free: pulled off it by the unmodelled error
    assert abs(held.l_gnss[2] - ds.l_gnss[2]) < 1e-4
    assert held.sigmas["l_gnss"][2] == pytest.approx(0.05, rel=1e-3)
    assert abs(free.l_gnss[2] - ds.l_gnss[2]) > 0.002
    # the reported deviation is judged against the prior: the free solve's is what a check would flag
    assert _entry(free.to_report(), "l_gnss", "z")["observable"] is True  # screening off
    obs = next(c for c in rep["checks"] if c["check"] == "gnss_imu.observability")
    assert obs["status"] == "warn" and "l_gnss.z" in obs["reason"]


def test_weak_components_off_the_datum_stay_estimated(tilt_biased) -> None:
    """The scale factors are as weak as the antenna height (posterior / prior sigma ~1) but not
    correlated with the GNSS datum: they stay estimated; the antenna height is a near-gauge
    direction (correlation with the trajectory's mean height ~1) and is held."""
    _, held, _ = tilt_biased
    rep = held.to_report()
    z = _entry(rep, "l_gnss", "z")
    assert z["datum_correlation"] > 0.99
    for axis in ("x", "y", "z"):
        g = _entry(rep, "gyro_scale", axis)
        assert g["sigma_ratio"] > 0.7 and g["datum_correlation"] < 0.5
        assert g["observable"] and not g["held_at_prior"]
    assert not any(n.startswith(("gyro_scale", "accel_scale"))
                   for n in rep["calibration"]["observability"]["not_observable"])


def test_held_solve_starts_from_the_free_solution_moved_to_the_holds(tilt_biased) -> None:
    """The held re-solve starts at the free solution with the held components at their priors and
    the others moved along their regression on them: its first cost is the free optimum's plus the
    held components' share, not the hold priors' (deviation / (1e-3 prior sigma))^2 / 2."""
    _, held, free = tilt_biased
    conv = held.to_report()["convergence"]
    hist = conv["history"]
    first_held = next(h for h in hist if h.get("held_at_prior"))
    free_cost = conv["before_holding"]["final_cost"]
    assert first_held["cost"] < 1.5 * free_cost + 10.0
    assert conv["final_cost"] == pytest.approx(first_held["cost"], rel=0.05)


def test_observed_horizontal_lever_is_still_estimated(tilt_biased) -> None:
    _, held, _ = tilt_biased
    x, y = _entry(held.to_report(), "l_gnss", "x"), _entry(held.to_report(), "l_gnss", "y")
    assert x["observable"] and y["observable"] and x["sigma_ratio"] < 0.3


@pytest.mark.slow  # fast loop: test_observed_horizontal_lever_is_still_estimated
def test_wrong_horizontal_prior_is_corrected_and_height_kept() -> None:
    ds = make_dataset(8.0, 400.0, 7.0, seed=0)
    prior = ds.l_gnss + np.array([0.03, -0.02, 0.0])  # a tape measurement 3 / 2 cm off horizontally
    res = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(prior), ds.frame, perturbed_init(ds))
    s = res.sigmas["l_gnss"]
    assert np.all(np.abs(res.l_gnss[:2] - ds.l_gnss[:2]) < 3 * s[:2])
    assert np.all(np.abs(res.l_gnss[:2] - prior[:2]) > 0.01)  # moved off the prior, to the truth
    assert abs(res.l_gnss[2] - prior[2]) < 1e-4
    rep = res.to_report()
    assert rep["calibration"]["l_gnss_observable"] == [True, True, False]
    assert len(rep["calibration"]["l_gnss_sigma_ratio"]) == 3
    # history: the free solve, then the held one
    assert any(h.get("held_at_prior") for h in rep["convergence"]["history"])
    assert rep["convergence"]["before_holding"]["converged"]


def _spd(n: int, seed: int) -> np.ndarray:
    A = np.random.default_rng(seed).normal(size=(3 * n, n))
    return A.T @ A + 0.1 * np.eye(n)


def test_held_posterior_is_the_conditional_plus_the_prior_spread() -> None:
    import scipy.sparse as sp

    H = _spd(12, 1)
    C = np.linalg.inv(H)
    h = np.array([3, 7])
    sig_h = np.array([0.9, 1.4]) * np.sqrt(np.diag(C)[h])  # priors wider than the posteriors
    post = HeldPosterior(cov_mod.factor_posterior(sp.csc_matrix(H)), h, sig_h)
    o = np.setdiff1d(np.arange(12), h)
    G = C[np.ix_(o, h)] @ np.linalg.inv(C[np.ix_(h, h)])
    cond = C[np.ix_(o, o)] - G @ C[np.ix_(h, o)]
    expect_oo = cond + G @ np.diag(sig_h**2) @ G.T
    got = post.covariance(np.arange(12))
    assert np.allclose(got[np.ix_(o, o)], expect_oo, rtol=1e-8, atol=1e-12)
    assert np.allclose(got[np.ix_(h, h)], np.diag(sig_h**2), rtol=1e-8, atol=1e-12)
    if post.can_sample:
        Z = post.samples(40000, np.random.default_rng(2))
        emp = Z @ Z.T / Z.shape[1]
        assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(got)), rtol=0.03)


def test_datum_correlation_matches_the_dense_inverse() -> None:
    import scipy.sparse as sp

    from kls_fusion.estimation.precision.observability import datum_correlation, datum_functional

    n = 14
    H = _spd(n, 3)
    pos = np.arange(12).reshape(4, 3)  # 4 "control points" of E/N/U, then two calibration unknowns
    cols = np.array([12, 13])
    Cfull = np.linalg.inv(H)
    A = datum_functional(n, pos)
    got = datum_correlation(cov_mod.factor_posterior(sp.csc_matrix(H)), cols, Cfull[np.ix_(cols, cols)], A)
    c = Cfull[cols] @ A
    Cdd = A.T @ Cfull @ A
    expect = np.sqrt(np.einsum("kd,de,ke->k", c, np.linalg.inv(Cdd), c) / np.diag(Cfull)[cols])
    assert np.allclose(got, expect, rtol=1e-8)
    # an unknown that is the datum itself up to a little noise correlates ~1
    J = np.zeros((n + 1, n))
    J[:n] = np.linalg.cholesky(H).T
    J[n, 12], J[n, :12:3] = 1e3, 1e3 / 4  # row: x12 + mean E ~ 0, precisely
    H2 = J.T @ J
    C2 = np.linalg.inv(H2)
    r = datum_correlation(cov_mod.factor_posterior(sp.csc_matrix(H2)), cols, C2[np.ix_(cols, cols)], A)
    assert r[0] > 0.99 and r[1] < r[0]


def test_screen_holds_weak_components_only_on_the_datum() -> None:
    p = CalibrationPrior("l_gnss", "l_gnss", np.arange(3), np.zeros(3), np.full(3, 0.05))
    C = np.diag([0.005, 0.045, 0.049]) ** 2
    e = screen([p], C, 0.7, np.array([0.95, 0.3, 0.99]), 0.9)
    # x: strong (ratio 0.1) though on the datum; y: weak, off the datum; z: weak and on it
    assert [x["observable"] for x in e] == [True, True, False]
    assert e[2]["datum_correlation"] == pytest.approx(0.99)
    # min correlation 0: every weak component held (the posterior / prior sigma rule alone)
    assert [x["observable"] for x in screen([p], C, 0.7, np.array([0.95, 0.3, 0.99]), 0.0)] == [True, False, False]


def test_warm_start_is_the_conditional_mean() -> None:
    """For a linear Gaussian problem the warm start lands on the held optimum: the free solution
    minus the regression on the held components' deviations."""
    import scipy.sparse as sp

    H = _spd(10, 4)
    C = np.linalg.inv(H)
    h = np.array([2, 6])
    x_free = np.random.default_rng(5).normal(size=10)
    post = HeldPosterior(cov_mod.factor_posterior(sp.csc_matrix(H)), h, np.sqrt(np.diag(C)[h]))
    x = x_free + post.warm_start(x_free[h])  # priors at 0
    assert np.allclose(x[h], 0.0, atol=1e-10)
    # the minimum of (x - x_free)^T H (x - x_free) subject to x_h = 0
    o = np.setdiff1d(np.arange(10), h)
    x_o = x_free[o] - np.linalg.solve(H[np.ix_(o, o)], H[np.ix_(o, h)] @ (0.0 - x_free[h]))
    assert np.allclose(x[o], x_o, rtol=1e-8, atol=1e-10)


def test_screen_flags_components_above_the_ratio() -> None:
    p = CalibrationPrior("l_gnss", "l_gnss", np.arange(3), np.zeros(3), np.full(3, 0.05))
    C = np.diag([0.005, 0.03, 0.049]) ** 2
    e = screen([p], C, 0.7)
    assert [x["observable"] for x in e] == [True, True, False]
    assert e[2]["sigma_ratio"] == pytest.approx(0.98)
    assert all(x["observable"] for x in screen([p], C, 0.0))  # 0: screening off


def test_step_checks_grade_convergence_priors_and_factors() -> None:
    lm = {"converged": False, "reason": "max_iterations", "iterations": 20,
          "history": [{"cost": 100.0}, {"cost": 50.0}, {"cost": 45.0}]}
    c = step_checks.convergence_check("gnss_imu", lm, 20, 1e-6)
    assert c.status == "fail" and "max_iterations 20" in c.reason and "10 %" in c.reason
    ok = step_checks.convergence_check("gnss_imu", {"converged": True, "iterations": 4, "reason": "x"}, 20, 1e-6)
    assert ok.status == "pass"
    entries = [{"parameter": "boresight", "axis": "y", "deviation_prior_sigma": 6.0},
               {"parameter": "accel_scale", "axis": "z", "deviation_prior_sigma": -4.0},
               {"parameter": "imu_delay", "axis": "", "deviation_prior_sigma": 1.0}]
    st = [c.status for c in step_checks.prior_checks("joint", entries)]
    assert st == ["fail", "warn", "pass"]
    vf = {"groups": {"gyro": {"sigma_factor": 28.0}, "gnss_fixed": {"sigma_factor": 1.1}}, "converged": True}
    f = step_checks.variance_factor_checks("gnss_imu", vf)
    assert f[0].status == "warn" and "gyro noise 28x the configured density" in f[0].reason
    assert f[1].status == "pass"
    est = [{"group": "gnss_fixed", "n": 300, "redundancy": 250.0, "factor": 36.0, "estimable": True},
           {"group": "gyro", "n": 9000, "redundancy": 20.0, "factor": 1.0, "estimable": False},
           {"group": "plane_tilt", "n": 900, "redundancy": 800.0, "factor": 0.16, "estimable": True}]
    r = step_checks.residual_checks("joint", est, False)
    assert [c.status for c in r] == ["fail", "pass", "warn"]
    assert "not testable" in r[1].reason
    for d in step_checks.step_checks("joint", lm, est, [dict(entries[0], observable=False, sigma_ratio=0.9)], vf,
                                     max_iterations=20, tolerance=1e-6, max_ratio=0.7):
        assert Check.from_dict(d).status in ("pass", "warn", "fail")


def test_report_has_checks_for_every_estimated_component() -> None:
    ds = make_dataset(4.0, 200.0, 7.0, seed=5)
    res = adjust_gnss_imu(ds.imu, ds.epochs, _cfg(ds.l_gnss, variance_components=False), ds.frame, perturbed_init(ds))
    rep = res.to_report()
    names = {c["check"] for c in rep["checks"]}
    for comp in ("l_gnss.x", "l_gnss.y", "l_gnss.z", "imu_delay", "gyro_scale.z", "accel_bias_turn_on.z"):
        assert f"gnss_imu.prior.{comp}" in names
    assert {"gnss_imu.convergence", "gnss_imu.observability", "gnss_imu.residuals.gyro"} <= names
    assert "quality" not in rep["info"]
    assert rep["variance_factors"] is None  # solver.variance_components off


# ----------------------------------------------------------------- variance components


def _vce_run(ds, k_imu: float, k_gnss: float, on: bool = True, knots: float = 0.01):
    """Step 3 with the IMU noise densities and the GNSS sigmas configured k times the truth (knots
    every 4 IMU samples: the IMU rows keep redundancy, see variance_components)."""
    from kls_fusion.estimation.inertial.preprocess import GnssEpochs

    e = ds.epochs
    epochs = GnssEpochs(e.t_ns, e.enu, e.cov * k_gnss**2, e.quality, e.weight, e.keep)
    cfg = replace(Config(), extrinsics={"l_gnss": ds.l_gnss.tolist()}, gnss={"correlated.fraction": 0.0},
                  imu={"gyro.noise_density": 1e-4 * k_imu, "accel.noise_density": 1e-3 * k_imu},
                  solver={"variance_components": on, "knot_spacing_s": knots, "variance_component_iterations": 10})
    res = adjust_gnss_imu(ds.imu, epochs, cfg, ds.frame, perturbed_init(ds))
    tt = ds.imu.t_ns[40:-40] - int(ds.delay_s * 1e9)
    rmse = float(np.sqrt(np.mean(np.sum((res.poses(tt).p - ds.true_poses(tt).p) ** 2, axis=1))))
    return res, rmse


@pytest.fixture(scope="module")
def vce_data():
    return make_dataset(6.0, 400.0, 7.0, seed=4)


@pytest.mark.slow  # fast loop: test_joint_adjustment's test_variance_components_find_misstated_feature_sigmas
def test_variance_components_recover_wrong_sigmas(vce_data) -> None:
    ds = vce_data
    right, rmse_right = _vce_run(ds, 1.0, 1.0)
    vf = right.to_report()["variance_factors"]
    assert vf["converged"]
    for g in ("gyro", "accel", "gnss_none"):
        assert vf["groups"][g]["sigma_factor"] == pytest.approx(1.0, abs=0.12)
    # IMU densities 10x too small and GNSS sigmas 3x too small: the estimated sigma factors undo it
    wrong, rmse_wrong = _vce_run(ds, 0.1, 1.0 / 3.0)
    g = wrong.to_report()["variance_factors"]["groups"]
    assert g["gyro"]["sigma_factor"] == pytest.approx(10.0, rel=0.15)
    assert g["accel"]["sigma_factor"] == pytest.approx(10.0, rel=0.15)
    assert g["gnss_none"]["sigma_factor"] == pytest.approx(3.0, rel=0.15)
    assert rmse_wrong < 1.2 * rmse_right
    checks = {c["check"]: c for c in wrong.to_report()["checks"]}
    assert checks["gnss_imu.variance_factor.gyro"]["status"] == "warn"
    assert "x the configured density" in checks["gnss_imu.variance_factor.gyro"]["reason"]
    # GNSS sigmas 10x too large stay (the GNSS factor's lower bound 1: residuals of time-correlated
    # GNSS errors understate them), and the residual check says they are pessimistic
    pess, _ = _vce_run(ds, 1.0, 10.0)
    rep = pess.to_report()
    assert rep["variance_factors"]["groups"]["gnss_none"]["sigma_factor"] == pytest.approx(1.0)
    res_gnss = {c["check"]: c for c in rep["checks"]}["gnss_imu.residuals.gnss_none"]
    assert res_gnss["status"] == "warn" and res_gnss["value"] < 0.5
    # without the estimation, the same configuration's residual checks flag the GNSS sigmas
    off, _ = _vce_run(ds, 0.1, 10.0, on=False)
    res_gnss = {c["check"]: c for c in off.to_report()["checks"]}["gnss_imu.residuals.gnss_none"]
    assert res_gnss["status"] == "warn" and res_gnss["value"] < 0.5


@pytest.mark.slow  # fast loop: test_joint_adjustment's test_variance_components_find_misstated_feature_sigmas
def test_imu_factors_from_the_samples_with_knots_at_the_imu_rate(vce_data) -> None:
    """Knots at the IMU rate (the default): the splines follow the IMU rows, which keep no redundancy;
    the gyro and accelerometer factors come from the samples' second differences instead, and a
    30x too large IMU density (the heading 4x worse without the estimation) gives the solution of
    the right one."""
    ds = vce_data
    right, rmse_right = _vce_run(ds, 1.0, 1.0, knots=0.0)
    g = right.to_report()["variance_factors"]["groups"]
    assert g["gyro"]["method"] == "second_difference" and g["gnss_none"]["method"] == "helmert"
    assert g["gyro"]["sigma_factor"] == pytest.approx(1.0, abs=0.1)
    assert g["accel"]["sigma_factor"] == pytest.approx(1.0, abs=0.1)
    wrong, rmse_wrong = _vce_run(ds, 30.0, 1.0, knots=0.0)
    g = wrong.to_report()["variance_factors"]["groups"]
    assert g["gyro"]["sigma_factor"] == pytest.approx(1 / 30.0, rel=0.1)
    assert rmse_wrong < 1.2 * rmse_right


def test_variance_factors_are_bounded_per_group() -> None:
    """Planes never below their point-noise floor, GNSS never below the configured sigmas; the IMU
    within 1e-4..1e4 in variance; a group at its bound gets factor 1 (settled)."""
    from kls_fusion.estimation.precision.variance_components import VarianceGroup, bounded, factor_bounds

    g = [VarianceGroup(n, None, slice(0, 1)) for n in ("plane_offset", "plane_tilt", "gnss_fixed", "gyro")]
    assert bounded(g, [0.07, 0.8, 0.49, 16.0]) == pytest.approx([1.0, 1.0, 1.0, 16.0])
    assert bounded(g, [3.0, 1.2, 2.5, 1e-5]) == pytest.approx([3.0, 1.2, 2.5, 1e-4])
    g[2].factor = 4.0  # GNSS already scaled up 2x in sigma: it may come back to the configured sigma only
    assert bounded(g[2:3], [0.1]) == pytest.approx([0.25])
    assert factor_bounds("plane_offset")[0] == 1.0 and factor_bounds("gnss_float")[0] == 1.0
