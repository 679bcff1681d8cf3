"""Trajectory 1-sigma from posterior samples: the whitening is exact, and the sampled pose
spread of a solved GNSS/IMU problem matches the exact marginal covariance of its poses
(numerical pose Jacobian times the dense inverse of the information matrix)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from kls_fusion.config import Config, replace  # noqa: E402
from kls_fusion.errors import EstimationError  # noqa: E402
from kls_fusion.estimation.solver import covariance as cov_mod  # noqa: E402
from kls_fusion.estimation.steps.gnss_imu import build_gnss_imu_problem, solve_gnss_imu, trajectory_poses  # noqa: E402
from kls_fusion.geometry import so3  # noqa: E402
from kls_fusion.sim.gnss_imu_truth import make_dataset, perturbed_init  # noqa: E402


def trajectory_state(model, params, t_ns):  # type: ignore[no-untyped-def]
    """Poses and velocities (n, 3) at physical times t_ns: the quantities the pose map linearizes."""
    v = model.position(params).evaluate(model.spline_time(model.seconds(t_ns), params), 1)
    return trajectory_poses(model, params, t_ns), v


def _spd(n: int, seed: int) -> sp.csc_matrix:
    A = sp.random(n, n, 0.05, random_state=seed)
    D = sp.diags(np.logspace(-3, 3, n))  # badly scaled, as normal matrices are
    return sp.csc_matrix(D @ (A @ A.T + sp.eye(n)) @ D)


def test_whitening_and_covariance_reproduce_the_inverse() -> None:
    H = _spd(60, 1)
    Hinv = np.linalg.inv(H.toarray())
    post = cov_mod.factor_posterior(H)
    Z = post.whiten(np.eye(60))
    assert np.allclose(Z @ Z.T, Hinv, rtol=1e-8, atol=1e-12 * np.abs(Hinv).max())
    cols = np.array([3, 17, 41])
    assert np.allclose(post.covariance(cols), Hinv[np.ix_(cols, cols)], rtol=1e-8)
    post.release()
    with pytest.raises(EstimationError, match="released"):
        post.samples(1, np.random.default_rng(0))


def test_two_level_decomposition_is_exact_for_any_coarse_basis() -> None:
    H = _spd(80, 2)
    Hinv = np.linalg.inv(H.toarray())
    V = sp.random(80, 7, 0.3, random_state=3, format="csc") + sp.eye(80, 7, format="csc")
    post = cov_mod.factor_posterior(H, coarse=V)
    cols = np.array([0, 5, 79, 33])
    assert np.allclose(post.covariance(cols), Hinv[np.ix_(cols, cols)], rtol=1e-7)
    Z = post.samples(20000, np.random.default_rng(5))
    emp = Z[cols] @ Z[cols].T / Z.shape[1]
    assert np.allclose(emp, Hinv[np.ix_(cols, cols)], rtol=0.06, atol=0.06 * np.abs(Hinv[cols][:, cols]).max())
    b = np.random.default_rng(6).normal(size=(80, 2))
    assert np.allclose(post.solve(b), Hinv @ b, rtol=1e-7, atol=1e-9 * np.abs(Hinv @ b).max())
    assert post.solve(b[:, 0]).shape == (80,)


def test_two_level_solve_is_exact_on_the_coarse_span_with_a_ridged_factor() -> None:
    import warnings

    H = _spd(80, 4)
    V = sp.random(80, 7, 0.3, random_state=5, format="csc") + sp.eye(80, 7, format="csc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        post = cov_mod.factor_posterior(H, coarse=V, min_ridge=1e-6)
    assert post.ridge >= 1e-6
    c = np.random.default_rng(7).normal(size=7)
    x = V @ c
    assert np.allclose(post.solve(H @ x), x, rtol=1e-9, atol=1e-9 * np.abs(x).max())


@pytest.fixture(scope="module")
def solved():
    ds = make_dataset(3.0, 100.0, 7.0, seed=2)
    cfg = replace(Config(), extrinsics={"l_gnss": (ds.l_gnss + [0.02, -0.01, 0.03]).tolist()},
                  gnss={"correlated.fraction": 0.0, "robust.loss": "none"},
                  solver={"pose_sigma.samples": 600, "pose_sigma.rate_hz": 2.0,
                          # compared with H^-1 of the solved problem: no component held at its prior
                          # (the held estimate's covariance is not that; test_observability checks it)
                          "observable_max_sigma_ratio": 0.0})
    setup = build_gnss_imu_problem(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds))
    res = solve_gnss_imu(setup, cfg)
    return setup, res


@pytest.mark.slow  # fast loop: the two-level sampling tests above against the dense inverse
def test_sampled_pose_sigma_matches_the_exact_marginal(solved) -> None:
    setup, res = solved
    prob, model = setup.problem, setup.model
    spread = res.pose_spread
    assert spread is not None and spread.n_samples == 600
    t = spread.t_ns
    # exact: pose Jacobian by central differences through the problem's retraction, times H^-1
    ev = prob.evaluate(jacobians=True)
    J, _ = prob.assemble(ev)
    H = (J.T @ J).toarray()
    Hinv = np.linalg.inv(H)
    base, v0 = trajectory_state(model, prob.params, t)
    R0t = np.swapaxes(so3.quat_to_matrix(base.q), 1, 2)
    n = H.shape[0]
    A = np.empty((t.shape[0], 9, n))
    eps = 1e-6
    for i in range(n):
        dx = np.zeros(n)
        dx[i] = eps
        plus, vp = trajectory_state(model, prob.retract(dx), t)
        minus, vm = trajectory_state(model, prob.retract(-dx), t)
        A[:, 0:3, i] = (plus.p - minus.p) / (2 * eps)
        A[:, 3:6, i] = (vp - vm) / (2 * eps)
        A[:, 6:9, i] = (so3.log(so3.quat_to_matrix(plus.q) @ R0t) - so3.log(so3.quat_to_matrix(minus.q) @ R0t)) / (2 * eps)
    exact = np.sqrt(np.einsum("tai,ij,taj->ta", A, Hinv, A))
    sampled = np.hstack([spread.position_sigma(), spread.velocity_sigma(), np.radians(spread.attitude_sigma_deg())])
    # 600 samples: relative standard error 1/sqrt(1200) = 2.9 %; allow 4.5 of them
    rel = sampled / exact - 1.0
    print("max |relative error| per component", np.abs(rel).max(axis=0).round(3), "mean", np.mean(rel).round(4))
    assert np.abs(rel).max() < 0.13, np.abs(rel).max(axis=0)
    assert abs(np.mean(rel)) < 0.03  # no bias


def test_pose_sigma_in_report_and_off_switch(solved) -> None:
    setup, res = solved
    rep = res.to_report()["calibration"]
    assert rep["pose_sigma_samples"] == 600
    # the mean over the run is known at least as well as any single epoch
    assert np.all(np.asarray(rep["mean_attitude_sigma_deg_about_map_enu"])
                  <= np.asarray(rep["attitude_sigma_deg_about_map_enu"]).max(axis=0))
    assert np.asarray(rep["position_sigma_m"]).shape == (res.pose_spread.t_ns.shape[0], 3)
    cfg = replace(Config(), gnss={"correlated.fraction": 0.0}, solver={"pose_sigma.samples": 0})
    ds = make_dataset(3.0, 100.0, 7.0, seed=2)
    quiet = solve_gnss_imu(build_gnss_imu_problem(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds)), cfg)
    assert quiet.pose_spread is None and "position_sigma_m" not in quiet.to_report()["calibration"]


def test_sigma_grid_ends_exactly_on_the_range() -> None:
    from kls_fusion.estimation.precision.pose_sigma import sigma_times_ns

    lo, hi = 1_718_179_200_097_985_944, 1_718_179_608_522_985_943  # float64 cannot hold these
    t = sigma_times_ns(lo, hi, 2.0)
    assert t[0] == lo and t[-1] == hi and np.all(np.diff(t) > 0) and t.shape[0] == 818


@pytest.mark.slow  # fast loop: test_two_level_solve_is_exact_on_the_coarse_span_with_a_ridged_factor
def test_coarse_basis_keeps_the_soft_directions_a_ridge_would_pin() -> None:
    # 12 s at 200 Hz with the correlated GNSS model: the common translation and the lever-arm /
    # delay directions are held by the GNSS bias prior only.  A factor with a relative ridge
    # (as the full-length runs need) makes them 10-100x too sure; the coarse basis restores them.
    import warnings

    from kls_fusion.estimation.solver import lm
    from kls_fusion.estimation.solver.coarse_space import coarse_space

    ds = make_dataset(12.0, 200.0, 7.0, seed=2)
    cfg = replace(Config(), gnss={"correlated.fraction": 0.7}, solver={"pose_sigma.samples": 0})
    prob = build_gnss_imu_problem(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds)).problem
    res = lm.solve(prob, lm.LmOptions(max_iterations=10))
    assert res.ridge == 0.0  # this size still factors without a ridge: the reference
    o = prob.ordering()
    cols = np.concatenate([o["position"][::700], o["l_gnss"], o["imu_delay"], o["rotation"][2::700]])
    exact = np.sqrt(np.diag(cov_mod.factor_posterior(res.H).covariance(cols)))
    V = coarse_space(prob, {"position": "euclidean", "rotation": "so3"}, 0.25)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plain = np.sqrt(np.diag(cov_mod.factor_posterior(res.H, min_ridge=1e-10).covariance(cols)))
    two_level = np.sqrt(np.diag(cov_mod.factor_posterior(res.H, coarse=V, min_ridge=1e-10).covariance(cols)))
    assert (plain / exact).min() < 0.05  # what the ridge alone does
    assert np.all(np.abs(two_level / exact - 1.0) < 0.05), two_level / exact
    # the same basis as the steps' preconditioner: the same minimum
    x_ref = {k: b.value.copy() for k, b in prob.params.items()}
    prob2 = build_gnss_imu_problem(ds.imu, ds.epochs, cfg, ds.frame, perturbed_init(ds)).problem
    res2 = lm.solve(prob2, lm.LmOptions(max_iterations=10), coarse=V)
    assert res2.converged and abs(res2.cost - res.cost) < 1e-6 * res.cost
    assert np.abs(prob2.params["position"].value - x_ref["position"]).max() < 1e-5
